//! LCM: the message trait, the generated message types, and the transport over liblcm.

pub mod codec;
mod ffi;
pub mod message;
pub mod transport;
pub use message::{DecodeError, EncodeError, LcmMessage};
pub use transport::{Inbox, Lcm, LcmError, RawMessage, Received};
