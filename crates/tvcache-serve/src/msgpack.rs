//! The MessagePack of the wire: a decoder that borrows from the received frame and bounds what
//! it allocates, and the few writers the replies need.
//!
//! The decoder walks `rmp`'s markers itself instead of deserialising into owned values: strings
//! and binaries stay slices of the frame (an image is never copied), and a collection reserves
//! at most as many slots as the bytes left could encode and as the item budget allows, so a
//! length prefix that lies costs nothing.

use rmp::Marker;

/// Bounds of one decoded message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// Deepest nesting of arrays and maps.
    pub max_depth: usize,
    /// Most values in one message, every key, element and nested value counted.
    pub max_items: usize,
}

impl Limits {
    /// The server's: an observation is a map of a few arrays (each a map of four entries), so
    /// 8 levels and 4 096 values leave room for any client's extra keys while the decoded tree
    /// stays under 200 KiB whatever the message holds.
    pub const WIRE: Limits = Limits {
        max_depth: 8,
        max_items: 4096,
    };
}

/// One decoded MessagePack value, borrowing from the message.
#[derive(Debug, Clone, PartialEq)]
pub enum Value<'a> {
    /// `nil`.
    Nil,
    /// `true` / `false`.
    Bool(bool),
    /// A non-negative integer.
    UInt(u64),
    /// A negative integer.
    Int(i64),
    /// `float 32`, widened.
    F32(f32),
    /// `float 64`.
    F64(f64),
    /// `str`, checked UTF-8.
    Str(&'a str),
    /// `bin`.
    Bin(&'a [u8]),
    /// `array`.
    Array(Vec<Value<'a>>),
    /// `map`, in wire order.
    Map(Vec<(Value<'a>, Value<'a>)>),
    /// `ext` of a type the protocol does not use, kept for the error message.
    Ext(i8, &'a [u8]),
}

impl<'a> Value<'a> {
    /// The text of a `str`, or of a `bin` holding UTF-8 (numpy arrays' keys are `bin`).
    pub fn as_text(&self) -> Option<&'a str> {
        match *self {
            Value::Str(s) => Some(s),
            Value::Bin(b) => std::str::from_utf8(b).ok(),
            _ => None,
        }
    }

    /// The entry of a map whose key reads as `key` (a `str` or UTF-8 `bin`).
    pub fn get(&self, key: &str) -> Option<&Value<'a>> {
        match self {
            Value::Map(entries) => entries
                .iter()
                .find(|(k, _)| k.as_text() == Some(key))
                .map(|(_, v)| v),
            _ => None,
        }
    }

    /// The value as a non-negative integer.
    pub fn as_u64(&self) -> Option<u64> {
        match *self {
            Value::UInt(n) => Some(n),
            _ => None,
        }
    }

    /// What kind of value this is, for error messages.
    pub fn kind(&self) -> &'static str {
        match self {
            Value::Nil => "nil",
            Value::Bool(_) => "a boolean",
            Value::UInt(_) | Value::Int(_) => "an integer",
            Value::F32(_) | Value::F64(_) => "a float",
            Value::Str(_) => "a string",
            Value::Bin(_) => "binary data",
            Value::Array(_) => "an array",
            Value::Map(_) => "a map",
            Value::Ext(..) => "an extension value",
        }
    }

    /// Slots reserved by this value's collections and all nested ones: what the decoder
    /// allocated for the tree besides the value itself.
    pub fn reserved_slots(&self) -> usize {
        match self {
            Value::Array(items) => {
                items.capacity() + items.iter().map(Value::reserved_slots).sum::<usize>()
            }
            Value::Map(entries) => {
                entries.capacity()
                    + entries
                        .iter()
                        .map(|(k, v)| k.reserved_slots() + v.reserved_slots())
                        .sum::<usize>()
            }
            _ => 0,
        }
    }
}

/// Why a message is not MessagePack within the limits.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    /// The message ends inside a value.
    #[error("not msgpack: the message ends inside a value at byte {at} of {len}")]
    Truncated {
        /// Where the missing bytes were expected.
        at: usize,
        /// The message's length.
        len: usize,
    },
    /// The marker byte 0xc1, which MessagePack never uses.
    #[error("not msgpack: the reserved marker 0xc1 at byte {at}")]
    Reserved {
        /// Its position.
        at: usize,
    },
    /// A string that is not UTF-8.
    #[error("not msgpack: the string at byte {at} is not UTF-8")]
    Utf8 {
        /// Its position.
        at: usize,
    },
    /// Nesting deeper than [`Limits::max_depth`].
    #[error("the message nests deeper than {max} levels")]
    TooDeep {
        /// The limit.
        max: usize,
    },
    /// More values than [`Limits::max_items`].
    #[error("the message holds more than {max} values")]
    TooManyItems {
        /// The limit.
        max: usize,
    },
    /// Bytes after the first value.
    #[error("not msgpack: {extra} bytes follow the message's value")]
    Trailing {
        /// How many.
        extra: usize,
    },
}

/// Decodes one value that spans the whole of `bytes`.
pub fn decode(bytes: &[u8], limits: Limits) -> Result<Value<'_>, DecodeError> {
    let mut d = Decoder {
        bytes,
        pos: 0,
        items: 0,
        limits,
    };
    let value = d.value(0)?;
    match bytes.len() - d.pos {
        0 => Ok(value),
        extra => Err(DecodeError::Trailing { extra }),
    }
}

struct Decoder<'a> {
    bytes: &'a [u8],
    pos: usize,
    items: usize,
    limits: Limits,
}

impl<'a> Decoder<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], DecodeError> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|&end| end <= self.bytes.len())
            .ok_or(DecodeError::Truncated {
                at: self.bytes.len(),
                len: self.bytes.len(),
            })?;
        let out = &self.bytes[self.pos..end];
        self.pos = end;
        Ok(out)
    }

    fn array<const N: usize>(&mut self) -> Result<[u8; N], DecodeError> {
        let mut out = [0; N];
        out.copy_from_slice(self.take(N)?);
        Ok(out)
    }

    /// A big-endian length of `width` bytes (1, 2 or 4).
    fn len(&mut self, width: usize) -> Result<usize, DecodeError> {
        Ok(match width {
            1 => usize::from(self.array::<1>()?[0]),
            2 => usize::from(u16::from_be_bytes(self.array()?)),
            _ => u32::from_be_bytes(self.array()?) as usize,
        })
    }

    fn value(&mut self, depth: usize) -> Result<Value<'a>, DecodeError> {
        self.items += 1;
        if self.items > self.limits.max_items {
            return Err(DecodeError::TooManyItems {
                max: self.limits.max_items,
            });
        }
        let at = self.pos;
        let marker = Marker::from_u8(self.array::<1>()?[0]);
        Ok(match marker {
            Marker::FixPos(n) => Value::UInt(u64::from(n)),
            Marker::FixNeg(n) => Value::Int(i64::from(n)),
            Marker::Null => Value::Nil,
            Marker::True => Value::Bool(true),
            Marker::False => Value::Bool(false),
            Marker::U8 => Value::UInt(u64::from(self.array::<1>()?[0])),
            Marker::U16 => Value::UInt(u64::from(u16::from_be_bytes(self.array()?))),
            Marker::U32 => Value::UInt(u64::from(u32::from_be_bytes(self.array()?))),
            Marker::U64 => Value::UInt(u64::from_be_bytes(self.array()?)),
            Marker::I8 => int(i64::from(i8::from_be_bytes(self.array()?))),
            Marker::I16 => int(i64::from(i16::from_be_bytes(self.array()?))),
            Marker::I32 => int(i64::from(i32::from_be_bytes(self.array()?))),
            Marker::I64 => int(i64::from_be_bytes(self.array()?)),
            Marker::F32 => Value::F32(f32::from_be_bytes(self.array()?)),
            Marker::F64 => Value::F64(f64::from_be_bytes(self.array()?)),
            Marker::FixStr(n) => self.str(usize::from(n), at)?,
            Marker::Str8 => self.sized(1, |d, n| d.str(n, at))?,
            Marker::Str16 => self.sized(2, |d, n| d.str(n, at))?,
            Marker::Str32 => self.sized(4, |d, n| d.str(n, at))?,
            Marker::Bin8 => self.sized(1, |d, n| Ok(Value::Bin(d.take(n)?)))?,
            Marker::Bin16 => self.sized(2, |d, n| Ok(Value::Bin(d.take(n)?)))?,
            Marker::Bin32 => self.sized(4, |d, n| Ok(Value::Bin(d.take(n)?)))?,
            Marker::FixArray(n) => self.seq(usize::from(n), depth)?,
            Marker::Array16 => self.sized(2, |d, n| d.seq(n, depth))?,
            Marker::Array32 => self.sized(4, |d, n| d.seq(n, depth))?,
            Marker::FixMap(n) => self.map(usize::from(n), depth)?,
            Marker::Map16 => self.sized(2, |d, n| d.map(n, depth))?,
            Marker::Map32 => self.sized(4, |d, n| d.map(n, depth))?,
            Marker::FixExt1 => self.ext(1)?,
            Marker::FixExt2 => self.ext(2)?,
            Marker::FixExt4 => self.ext(4)?,
            Marker::FixExt8 => self.ext(8)?,
            Marker::FixExt16 => self.ext(16)?,
            Marker::Ext8 => self.sized(1, Decoder::ext)?,
            Marker::Ext16 => self.sized(2, Decoder::ext)?,
            Marker::Ext32 => self.sized(4, Decoder::ext)?,
            Marker::Reserved => return Err(DecodeError::Reserved { at }),
        })
    }

    fn sized(
        &mut self,
        width: usize,
        then: impl FnOnce(&mut Self, usize) -> Result<Value<'a>, DecodeError>,
    ) -> Result<Value<'a>, DecodeError> {
        let n = self.len(width)?;
        then(self, n)
    }

    fn str(&mut self, n: usize, at: usize) -> Result<Value<'a>, DecodeError> {
        let bytes = self.take(n)?;
        std::str::from_utf8(bytes)
            .map(Value::Str)
            .map_err(|_| DecodeError::Utf8 { at })
    }

    fn ext(&mut self, n: usize) -> Result<Value<'a>, DecodeError> {
        let [tag] = self.array::<1>()?;
        Ok(Value::Ext(tag as i8, self.take(n)?))
    }

    /// Room for `n` values that each need `per_value` bytes at least: never more than the bytes
    /// left or the item budget could hold.
    fn capacity(&self, n: usize, per_value: usize) -> usize {
        let left = (self.bytes.len() - self.pos) / per_value;
        let budget = self.limits.max_items.saturating_sub(self.items) / per_value;
        n.min(left).min(budget)
    }

    fn enter(&self, depth: usize) -> Result<usize, DecodeError> {
        if depth >= self.limits.max_depth {
            return Err(DecodeError::TooDeep {
                max: self.limits.max_depth,
            });
        }
        Ok(depth + 1)
    }

    fn seq(&mut self, n: usize, depth: usize) -> Result<Value<'a>, DecodeError> {
        let inner = self.enter(depth)?;
        let mut items = Vec::with_capacity(self.capacity(n, 1));
        for _ in 0..n {
            items.push(self.value(inner)?);
        }
        Ok(Value::Array(items))
    }

    fn map(&mut self, n: usize, depth: usize) -> Result<Value<'a>, DecodeError> {
        let inner = self.enter(depth)?;
        let mut entries = Vec::with_capacity(self.capacity(n, 2));
        for _ in 0..n {
            let key = self.value(inner)?;
            let value = self.value(inner)?;
            entries.push((key, value));
        }
        Ok(Value::Map(entries))
    }
}

/// A negative integer as [`Value::Int`], a non-negative one as [`Value::UInt`], as msgpack
/// encoders may use either marker for either.
fn int(n: i64) -> Value<'static> {
    match u64::try_from(n) {
        Ok(u) => Value::UInt(u),
        Err(_) => Value::Int(n),
    }
}

/// Writes MessagePack into a growing buffer. Writing into a `Vec` cannot fail (rmp's error type
/// for it is `Infallible`), so the writers return nothing.
#[derive(Debug, Default)]
pub struct Writer {
    /// The message so far.
    pub buf: Vec<u8>,
}

impl Writer {
    /// A map header of `len` entries.
    pub fn map(&mut self, len: usize) -> &mut Self {
        let _ = rmp::encode::write_map_len(&mut self.buf, len_u32(len));
        self
    }

    /// An array header of `len` elements.
    pub fn array(&mut self, len: usize) -> &mut Self {
        let _ = rmp::encode::write_array_len(&mut self.buf, len_u32(len));
        self
    }

    /// A string.
    pub fn str(&mut self, s: &str) -> &mut Self {
        let _ = rmp::encode::write_str(&mut self.buf, s);
        self
    }

    /// Binary data.
    pub fn bin(&mut self, b: &[u8]) -> &mut Self {
        let _ = rmp::encode::write_bin(&mut self.buf, b);
        self
    }

    /// A boolean.
    pub fn bool(&mut self, b: bool) -> &mut Self {
        let _ = rmp::encode::write_bool(&mut self.buf, b);
        self
    }

    /// A non-negative integer, in the smallest marker.
    pub fn uint(&mut self, n: u64) -> &mut Self {
        let _ = rmp::encode::write_uint(&mut self.buf, n);
        self
    }

    /// A `float 64`.
    pub fn f64(&mut self, x: f64) -> &mut Self {
        let _ = rmp::encode::write_f64(&mut self.buf, x);
        self
    }

    /// `nil`.
    pub fn nil(&mut self) -> &mut Self {
        let _ = rmp::encode::write_nil(&mut self.buf);
        self
    }

    /// A numpy array as openpi's `msgpack_numpy` packs one: a map with the `bin` keys
    /// `__ndarray__`, `data`, `dtype`, `shape`, so the client's object hook turns it back into an
    /// `np.ndarray`.
    pub fn ndarray_f32(&mut self, shape: &[usize], data: &[f32]) -> &mut Self {
        let mut bytes = Vec::with_capacity(4 * data.len());
        for x in data {
            bytes.extend_from_slice(&x.to_le_bytes());
        }
        self.map(4)
            .bin(b"__ndarray__")
            .bool(true)
            .bin(b"data")
            .bin(&bytes)
            .bin(b"dtype")
            .str("<f4")
            .bin(b"shape")
            .array(shape.len());
        for &n in shape {
            self.uint(n as u64);
        }
        self
    }
}

/// Lengths of what this server writes are far below `u32::MAX`; saturate rather than wrap.
fn len_u32(len: usize) -> u32 {
    u32::try_from(len).unwrap_or(u32::MAX)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check(bytes: &[u8], expected: Result<Value<'_>, DecodeError>) {
        assert_eq!(decode(bytes, Limits::WIRE), expected);
    }

    #[test]
    fn decodes_every_kind() {
        check(&[0x05], Ok(Value::UInt(5)));
        check(&[0xff], Ok(Value::Int(-1)));
        check(&[0xd0, 0x05], Ok(Value::UInt(5)));
        check(&[0xd1, 0xff, 0x00], Ok(Value::Int(-256)));
        check(&[0xcd, 0x01, 0x00], Ok(Value::UInt(256)));
        check(&[0xc0], Ok(Value::Nil));
        check(&[0xc3], Ok(Value::Bool(true)));
        check(&[0xca, 0x3f, 0x80, 0, 0], Ok(Value::F32(1.0)));
        check(&[0xa2, b'h', b'i'], Ok(Value::Str("hi")));
        check(&[0xc4, 0x02, 1, 2], Ok(Value::Bin(&[1, 2])));
        check(
            &[0x92, 0x01, 0xa1, b'a'],
            Ok(Value::Array(vec![Value::UInt(1), Value::Str("a")])),
        );
        check(
            &[0x81, 0xa1, b'k', 0xc2],
            Ok(Value::Map(vec![(Value::Str("k"), Value::Bool(false))])),
        );
        check(&[0xd4, 0x01, 0x07], Ok(Value::Ext(1, &[7])));
    }

    #[test]
    fn rejects_what_is_not_one_value() {
        check(&[], Err(DecodeError::Truncated { at: 0, len: 0 }));
        check(&[0xa3, b'a'], Err(DecodeError::Truncated { at: 2, len: 2 }));
        check(&[0xc1], Err(DecodeError::Reserved { at: 0 }));
        check(&[0xa1, 0xff], Err(DecodeError::Utf8 { at: 0 }));
        check(&[0x01, 0x02], Err(DecodeError::Trailing { extra: 1 }));
    }

    #[test]
    fn a_lying_length_reserves_nothing() {
        // An array claiming 2^32 − 1 elements, with one present.
        let v = decode(&[0xdd, 0xff, 0xff, 0xff, 0xff, 0x01], Limits::WIRE);
        assert_eq!(v, Err(DecodeError::Truncated { at: 6, len: 6 }));
        // A map claiming 65 535 entries, with two bytes left: room for one entry at most.
        let d = Decoder {
            bytes: &[0xde, 0xff, 0xff, 0x01, 0x02],
            pos: 3,
            items: 1,
            limits: Limits::WIRE,
        };
        assert_eq!(d.capacity(65_535, 2), 1);
    }

    #[test]
    fn limits_hold() {
        let deep = [0x91; 9].into_iter().chain([0x01]).collect::<Vec<_>>();
        check(&deep, Err(DecodeError::TooDeep { max: 8 }));
        let many = [0xdc, 0x10, 0x00]
            .into_iter()
            .chain([0x01; 4096])
            .collect::<Vec<_>>();
        check(&many, Err(DecodeError::TooManyItems { max: 4096 }));
    }

    #[test]
    fn writes_what_it_reads() {
        let mut w = Writer::default();
        w.map(3)
            .str("a")
            .uint(300)
            .str("b")
            .f64(0.5)
            .str("c")
            .ndarray_f32(&[2], &[1.0, -2.0]);
        let v = decode(&w.buf, Limits::WIRE).expect("valid");
        assert_eq!(v.get("a"), Some(&Value::UInt(300)));
        assert_eq!(v.get("b"), Some(&Value::F64(0.5)));
        let arr = v.get("c").expect("c");
        assert_eq!(arr.get("__ndarray__"), Some(&Value::Bool(true)));
        assert_eq!(arr.get("dtype"), Some(&Value::Str("<f4")));
        let data = [1.0f32.to_le_bytes(), (-2.0f32).to_le_bytes()].concat();
        assert_eq!(arr.get("data"), Some(&Value::Bin(&data)));
    }
}
