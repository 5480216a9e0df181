//! The trait every generated LCM message type implements, and its decode error.

/// Why a buffer did not decode. Decoding never panics and never allocates more than the
/// buffer could hold.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    #[error("fingerprint mismatch: expected {expected:#018x}, got {got:#018x}")]
    Fingerprint { expected: u64, got: u64 },
    #[error("buffer truncated: needed {needed} more bytes at offset {offset}")]
    Truncated { offset: usize, needed: usize },
    #[error("invalid array length {len} for {field}")]
    ArrayLength { field: &'static str, len: i64 },
    #[error("invalid string in {field}: {why}")]
    String {
        field: &'static str,
        why: &'static str,
    },
    #[error("{0} trailing bytes after the message")]
    Trailing(usize),
    #[error("{field}: {why}")]
    Invalid { field: &'static str, why: String },
    #[error("structs nested deeper than {limit}")]
    TooDeep { limit: usize },
}

/// Why a message could not be encoded: a variable array whose length disagrees with
/// its count member, a string with an interior NUL, or a string too long for LCM's
/// int32 length prefix.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum EncodeError {
    #[error("{field}: array length {len} disagrees with its count member {count}")]
    Length {
        field: &'static str,
        len: usize,
        count: i64,
    },
    #[error("{field}: string contains a NUL byte")]
    Nul { field: &'static str },
    #[error("{field}: string of {len} bytes is too long for LCM's int32 length")]
    TooLong { field: &'static str, len: usize },
}

/// An LCM message type: `encode` writes the 8-byte fingerprint then the fields
/// (big-endian); `decode` checks the fingerprint and the whole buffer.
pub trait LcmMessage: Sized {
    /// Fully qualified type name, e.g. `mbmpc.robot_state_t`.
    const TYPE_NAME: &'static str;
    /// The fingerprint exactly as lcm-gen computes it (the hash with its rotation).
    fn fingerprint() -> u64;
    /// Appends the encoded message (fingerprint first) to `buf`. On error `buf` is left
    /// as it was.
    fn encode_into(&self, buf: &mut Vec<u8>) -> Result<(), EncodeError>;
    /// Encodes into a new buffer.
    fn encode(&self) -> Result<Vec<u8>, EncodeError> {
        let mut buf = Vec::new();
        self.encode_into(&mut buf)?;
        Ok(buf)
    }
    /// Decodes a whole buffer (fingerprint first); trailing bytes are an error.
    fn decode(buf: &[u8]) -> Result<Self, DecodeError>;
}
