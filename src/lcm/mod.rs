//! LCM: the message trait, the generated message types, and the transport over liblcm.

pub mod codec;
pub mod message;
pub mod transport;
pub use message::{DecodeError, EncodeError, LcmMessage};
