//! Safe wrapper over liblcm (bindgen). (Placeholder.)
