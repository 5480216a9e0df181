//! Runtime helpers the generated message code calls (build_support/lcmgen): the
//! big-endian primitive codecs, a bounds-checked reader, and array helpers that check
//! counts against the remaining bytes before they allocate.

use super::message::{DecodeError, EncodeError};

/// Array elements of zero wire size (empty arrays, empty structs) one decode may create,
/// beyond one per buffer byte: bounds what a hostile count can make us allocate.
/// Elements that take bytes are bounded by the buffer itself.
const ZERO_SIZE_BUDGET: usize = 1 << 16;

/// Deepest nesting of structs a decode follows (only recursive types get near it): a
/// hostile chain of a recursive type must not overflow the stack.
pub const MAX_DEPTH: usize = 500;

/// A cursor over an encoded buffer. Every read is bounds checked.
#[derive(Debug)]
pub struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
    /// Zero-size array elements still allowed (see [`ZERO_SIZE_BUDGET`]).
    budget: usize,
    /// Structs being decoded, outermost included.
    depth: usize,
}

impl<'a> Reader<'a> {
    pub fn new(buf: &'a [u8]) -> Self {
        Reader {
            buf,
            pos: 0,
            budget: buf.len().saturating_add(ZERO_SIZE_BUDGET),
            depth: 0,
        }
    }

    /// Called by a generated struct decoder before its members (see [`MAX_DEPTH`]).
    pub fn enter(&mut self) -> Result<(), DecodeError> {
        if self.depth >= MAX_DEPTH {
            return Err(DecodeError::TooDeep { limit: MAX_DEPTH });
        }
        self.depth += 1;
        Ok(())
    }

    /// Called by a generated struct decoder after its members.
    pub fn leave(&mut self) {
        self.depth = self.depth.saturating_sub(1);
    }

    /// Bytes not yet read.
    pub fn remaining(&self) -> usize {
        self.buf.len() - self.pos
    }

    /// Offset of the next byte.
    pub fn position(&self) -> usize {
        self.pos
    }

    /// The next `n` bytes.
    pub fn take(&mut self, n: usize) -> Result<&'a [u8], DecodeError> {
        if n > self.remaining() {
            return Err(DecodeError::Truncated {
                offset: self.pos,
                needed: n - self.remaining(),
            });
        }
        let s = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn take_array<const N: usize>(&mut self) -> Result<[u8; N], DecodeError> {
        let s = self.take(N)?;
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        Ok(a)
    }

    /// Errors unless the whole buffer has been read.
    pub fn finish(&self) -> Result<(), DecodeError> {
        match self.remaining() {
            0 => Ok(()),
            n => Err(DecodeError::Trailing(n)),
        }
    }

    /// Checks that `count` elements of at least `min_size` bytes each fit in the rest
    /// of the buffer. Elements of no wire size (empty arrays or structs) cannot be
    /// checked that way; they are charged to a budget instead.
    fn reserve(
        &mut self,
        count: usize,
        min_size: usize,
        field: &'static str,
    ) -> Result<(), DecodeError> {
        match self.remaining().checked_div(min_size) {
            Some(fits) if count > fits => Err(DecodeError::Truncated {
                offset: self.pos,
                needed: count.saturating_mul(min_size) - self.remaining(),
            }),
            Some(_) => Ok(()),
            None if count > self.budget => Err(DecodeError::ArrayLength {
                field,
                len: i64::try_from(count).unwrap_or(i64::MAX),
            }),
            None => {
                self.budget -= count;
                Ok(())
            }
        }
    }
}

/// One LCM value: a primitive, a string or a generated struct (without fingerprint).
/// `field` names the member for error messages.
pub trait Field: Sized {
    fn encode_field(&self, field: &'static str, buf: &mut Vec<u8>) -> Result<(), EncodeError>;
    fn decode_field(r: &mut Reader<'_>, field: &'static str) -> Result<Self, DecodeError>;
}

macro_rules! number_field {
    ($($t:ty),*) => {$(
        impl Field for $t {
            fn encode_field(&self, _field: &'static str, buf: &mut Vec<u8>) -> Result<(), EncodeError> {
                buf.extend_from_slice(&self.to_be_bytes());
                Ok(())
            }
            fn decode_field(r: &mut Reader<'_>, _field: &'static str) -> Result<Self, DecodeError> {
                Ok(<$t>::from_be_bytes(r.take_array()?))
            }
        }
    )*};
}
number_field!(i8, i16, i32, i64, u8, f32, f64);

/// One byte, 1 or 0. Decoding takes any non-zero byte as true, as lcm-gen's C, Java
/// and Python decoders do.
impl Field for bool {
    fn encode_field(&self, _field: &'static str, buf: &mut Vec<u8>) -> Result<(), EncodeError> {
        buf.push(u8::from(*self));
        Ok(())
    }
    fn decode_field(r: &mut Reader<'_>, _field: &'static str) -> Result<Self, DecodeError> {
        Ok(r.take_array::<1>()?[0] != 0)
    }
}

/// int32 length including the terminating NUL, the UTF-8 bytes, the NUL.
impl Field for String {
    fn encode_field(&self, field: &'static str, buf: &mut Vec<u8>) -> Result<(), EncodeError> {
        if self.as_bytes().contains(&0) {
            return Err(EncodeError::Nul { field });
        }
        let len = i32::try_from(self.len() + 1).map_err(|_| EncodeError::TooLong {
            field,
            len: self.len(),
        })?;
        buf.extend_from_slice(&len.to_be_bytes());
        buf.extend_from_slice(self.as_bytes());
        buf.push(0);
        Ok(())
    }
    fn decode_field(r: &mut Reader<'_>, field: &'static str) -> Result<Self, DecodeError> {
        let len = i32::from_be_bytes(r.take_array()?);
        if len <= 0 {
            return Err(DecodeError::String {
                field,
                why: "length must count the terminating NUL (>= 1)",
            });
        }
        let bytes = r.take(len as usize)?;
        let (body, nul) = bytes.split_at(bytes.len() - 1);
        if nul != [0] {
            return Err(DecodeError::String {
                field,
                why: "missing terminating NUL",
            });
        }
        if body.contains(&0) {
            return Err(DecodeError::String {
                field,
                why: "NUL inside the string",
            });
        }
        match std::str::from_utf8(body) {
            Ok(s) => Ok(s.to_owned()),
            Err(_) => Err(DecodeError::String {
                field,
                why: "not UTF-8",
            }),
        }
    }
}

/// Checks a variable array's length against its count member before encoding it.
pub fn check_len(len: usize, count: i64, field: &'static str) -> Result<(), EncodeError> {
    if i64::try_from(len).ok() == Some(count) {
        Ok(())
    } else {
        Err(EncodeError::Length { field, len, count })
    }
}

/// Decodes `count` elements with `f`, each at least `min_size` bytes on the wire; a
/// negative count, or one the rest of the buffer cannot hold, is an error before any
/// allocation.
pub fn decode_vec<'a, T>(
    r: &mut Reader<'a>,
    count: i64,
    min_size: u64,
    field: &'static str,
    mut f: impl FnMut(&mut Reader<'a>) -> Result<T, DecodeError>,
) -> Result<Vec<T>, DecodeError> {
    let n = usize::try_from(count).map_err(|_| DecodeError::ArrayLength { field, len: count })?;
    let min = usize::try_from(min_size).unwrap_or(usize::MAX);
    r.reserve(n, min, field)?;
    let mut v = Vec::with_capacity(n);
    for _ in 0..n {
        v.push(f(r)?);
    }
    Ok(v)
}

/// Decodes a fixed-size array of `N` elements (same checks as [`decode_vec`]).
pub fn decode_fixed<'a, T, const N: usize>(
    r: &mut Reader<'a>,
    min_size: u64,
    field: &'static str,
    f: impl FnMut(&mut Reader<'a>) -> Result<T, DecodeError>,
) -> Result<[T; N], DecodeError> {
    let v = decode_vec(r, N as i64, min_size, field, f)?;
    <[T; N]>::try_from(v).map_err(|_| DecodeError::Invalid {
        field,
        why: format!("expected {N} elements"),
    })
}

/// Appends fingerprint and body; on error `buf` is truncated back to its old length.
pub fn encode_message<T: Field>(
    msg: &T,
    fingerprint: u64,
    buf: &mut Vec<u8>,
) -> Result<(), EncodeError> {
    let start = buf.len();
    buf.extend_from_slice(&fingerprint.to_be_bytes());
    match msg.encode_field("", buf) {
        Ok(()) => Ok(()),
        Err(e) => {
            buf.truncate(start);
            Err(e)
        }
    }
}

/// Checks the fingerprint, decodes the body, and rejects trailing bytes.
pub fn decode_message<T: Field>(buf: &[u8], fingerprint: u64) -> Result<T, DecodeError> {
    let mut r = Reader::new(buf);
    let got = u64::from_be_bytes(r.take_array()?);
    if got != fingerprint {
        return Err(DecodeError::Fingerprint {
            expected: fingerprint,
            got,
        });
    }
    let v = T::decode_field(&mut r, "")?;
    r.finish()?;
    Ok(v)
}
