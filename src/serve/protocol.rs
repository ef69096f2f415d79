//! openpi's wire format (SPEC §10): MessagePack maps, numpy arrays as
//! `{b"__ndarray__": True, b"data": bytes, b"dtype": dtype.str, b"shape": [..]}` and numpy scalars
//! as `{b"__npgeneric__": True, b"data": value, b"dtype": ..}` (openpi_client/msgpack_numpy.py).
//! The client only recognizes these maps by their **bin** keys, so replies use bin keys too.
//!
//! Decoding borrows from the received message (image bytes are never copied here) and reports
//! every problem as a message naming the key; nothing here trusts a length or a shape.

use rmpv::{Value, ValueRef};

/// Nesting deeper than this is refused (an observation is a map of arrays, at most a few deep;
/// rmpv's own limit, 1024, would let a hostile message recurse far).
const MAX_DEPTH: usize = 32;

/// The message as one msgpack value, with nothing after it.
pub fn decode(bytes: &[u8]) -> Result<ValueRef<'_>, String> {
    let mut rd = bytes;
    let v = rmpv::decode::read_value_ref_with_max_depth(&mut rd, MAX_DEPTH).map_err(|e| format!("malformed msgpack: {e}"))?;
    if !rd.is_empty() {
        return Err(format!("malformed msgpack: {} bytes after the first value", rd.len()));
    }
    Ok(v)
}

/// A map key as text: msgpack str, or bin holding UTF-8 (numpy-side bytes keys).
pub fn key_str<'a>(k: &'a ValueRef<'a>) -> Option<&'a str> {
    match k {
        ValueRef::String(s) => s.as_str(),
        ValueRef::Binary(b) => std::str::from_utf8(b).ok(),
        _ => None,
    }
}

/// The value under `key` of a map (str or bin key).
pub fn get<'a>(map: &'a [(ValueRef<'a>, ValueRef<'a>)], key: &str) -> Option<&'a ValueRef<'a>> {
    map.iter().find(|(k, _)| key_str(k) == Some(key)).map(|(_, v)| v)
}

/// What a msgpack value is, for error messages.
pub fn kind(v: &ValueRef) -> &'static str {
    match v {
        ValueRef::Nil => "nil",
        ValueRef::Boolean(_) => "a bool",
        ValueRef::Integer(_) => "an integer",
        ValueRef::F32(_) | ValueRef::F64(_) => "a float",
        ValueRef::String(_) => "a string",
        ValueRef::Binary(_) => "bytes",
        ValueRef::Array(_) => "an array",
        ValueRef::Map(m) if get(m, "__ndarray__").is_some() => "a numpy array",
        ValueRef::Map(_) => "a map",
        ValueRef::Ext(..) => "a msgpack extension",
    }
}

/// A borrowed numpy array.
#[derive(Debug)]
pub struct NdArray<'a> {
    /// numpy `dtype.str`, e.g. `|u1`, `<f4`, `<f8`.
    pub dtype: &'a str,
    pub shape: Vec<usize>,
    /// C-order bytes, exactly shape product × item size.
    pub data: &'a [u8],
}

impl NdArray<'_> {
    /// `[224, 224, 3]`, for messages.
    pub fn shape_str(&self) -> String {
        format!("{:?}", self.shape)
    }
}

/// Item size in bytes of a numeric numpy `dtype.str` (byte order, kind, size: `<f8`); `None` for
/// the kinds whose digits are not bytes (`<U5` is 20 bytes) or that are not numbers.
fn item_size(dtype: &str) -> Option<usize> {
    let kind = dtype.get(1..2)?;
    if !"biufc".contains(kind) {
        return None;
    }
    dtype.get(2..)?.parse::<usize>().ok().filter(|&n| n > 0)
}

/// The numpy array encoded in `v`; `what` names the key in errors.
pub fn ndarray<'a>(v: &'a ValueRef<'a>, what: &str) -> Result<NdArray<'a>, String> {
    let ValueRef::Map(m) = v else { return Err(format!("{what}: expected a numpy array, got {}", kind(v))) };
    if !matches!(get(m, "__ndarray__"), Some(ValueRef::Boolean(true))) {
        return Err(format!("{what}: expected a numpy array (a map with __ndarray__), got a map without it"));
    }
    let dtype = match get(m, "dtype") {
        Some(d) => key_str(d).ok_or_else(|| format!("{what}: dtype is {}, expected a numpy dtype string", kind(d)))?,
        None => return Err(format!("{what}: numpy array without dtype")),
    };
    let data = match get(m, "data") {
        Some(ValueRef::Binary(b)) => *b,
        Some(d) => return Err(format!("{what}: data is {}, expected bytes", kind(d))),
        None => return Err(format!("{what}: numpy array without data")),
    };
    let shape = match get(m, "shape") {
        Some(ValueRef::Array(s)) => s
            .iter()
            .map(|d| d.as_u64().and_then(|n| usize::try_from(n).ok()))
            .collect::<Option<Vec<usize>>>()
            .ok_or_else(|| format!("{what}: shape {s:?} is not a list of non-negative integers"))?,
        Some(s) => return Err(format!("{what}: shape is {}, expected a list", kind(s))),
        None => return Err(format!("{what}: numpy array without shape")),
    };
    let size = item_size(dtype).ok_or_else(|| format!("{what}: unknown dtype {dtype:?}"))?;
    let bytes = shape.iter().try_fold(size, |n, &d| n.checked_mul(d));
    if bytes != Some(data.len()) {
        return Err(format!("{what}: shape {shape:?} of dtype {dtype} needs {} bytes, data has {}", fmt_bytes(bytes), data.len()));
    }
    Ok(NdArray { dtype, shape, data })
}

fn fmt_bytes(b: Option<usize>) -> String {
    b.map_or_else(|| "more than usize::MAX".to_string(), |n| n.to_string())
}

/// A float vector from a float32/float64 numpy array (either byte order), a numpy float scalar
/// or a msgpack list of numbers. The caller checks the length and finiteness.
pub fn float_vector(v: &ValueRef, what: &str) -> Result<Vec<f64>, String> {
    if let ValueRef::Array(items) = v {
        let number = |x: &ValueRef| match x {
            ValueRef::F64(f) => Some(*f),
            ValueRef::F32(f) => Some(*f as f64),
            ValueRef::Integer(n) => n.as_f64(),
            _ => None,
        };
        return items
            .iter()
            .enumerate()
            .map(|(i, x)| number(x).ok_or_else(|| format!("{what}[{i}] is {}, expected a number", kind(x))))
            .collect();
    }
    let a = ndarray(v, what)?;
    if a.shape.len() != 1 {
        return Err(format!("{what}: expected a 1-D float array, got shape {}", a.shape_str()));
    }
    let be = a.dtype.starts_with('>');
    match a.dtype.get(1..) {
        Some("f4") => Ok(a
            .data
            .chunks_exact(4)
            .map(|c| {
                let b = [c[0], c[1], c[2], c[3]];
                (if be { f32::from_be_bytes(b) } else { f32::from_le_bytes(b) }) as f64
            })
            .collect()),
        Some("f8") => Ok(a
            .data
            .chunks_exact(8)
            .map(|c| {
                let mut b = [0u8; 8];
                b.copy_from_slice(c);
                if be {
                    f64::from_be_bytes(b)
                } else {
                    f64::from_le_bytes(b)
                }
            })
            .collect()),
        _ => Err(format!("{what}: dtype {} is not float32 or float64", a.dtype)),
    }
}

/// Text from a msgpack string, or a numpy `str_` scalar (`__npgeneric__` with a string).
pub fn text<'a>(v: &'a ValueRef<'a>, what: &str) -> Result<&'a str, String> {
    match v {
        ValueRef::String(s) => s.as_str().ok_or_else(|| format!("{what}: the string is not valid UTF-8")),
        ValueRef::Map(m) if get(m, "__npgeneric__").is_some() => match get(m, "data") {
            Some(d @ ValueRef::String(_)) => text(d, what),
            Some(d) => Err(format!("{what}: expected text, got a numpy scalar holding {}", kind(d))),
            None => Err(format!("{what}: numpy scalar without data")),
        },
        _ => Err(format!("{what}: expected a string, got {}", kind(v))),
    }
}

/// A msgpack map with str keys (what openpi's client reads as a dict).
pub fn map(entries: Vec<(&str, Value)>) -> Value {
    Value::Map(entries.into_iter().map(|(k, v)| (Value::from(k), v)).collect())
}

/// A float32 array in numpy's encoding, with the bin keys the client looks for.
pub fn f32_ndarray(shape: &[usize], data: &[f32]) -> Value {
    let bytes: Vec<u8> = data.iter().flat_map(|x| x.to_le_bytes()).collect();
    let bin = |k: &str| Value::Binary(k.as_bytes().to_vec());
    Value::Map(vec![
        (bin("__ndarray__"), Value::Boolean(true)),
        (bin("data"), Value::Binary(bytes)),
        (bin("dtype"), Value::from("<f4")),
        (bin("shape"), Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect())),
    ])
}

/// `v` as msgpack bytes.
pub fn encode(v: &Value) -> Vec<u8> {
    let mut out = vec![];
    rmpv::encode::write_value(&mut out, v).expect("writing to a Vec cannot fail");
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn array_msg(dtype: &str, shape: &[u64], data: &[u8]) -> Vec<u8> {
        let bin = |k: &str| Value::Binary(k.as_bytes().to_vec());
        encode(&Value::Map(vec![
            (bin("__ndarray__"), Value::Boolean(true)),
            (bin("data"), Value::Binary(data.to_vec())),
            (bin("dtype"), Value::from(dtype)),
            (bin("shape"), Value::Array(shape.iter().map(|&d| Value::from(d)).collect())),
        ]))
    }

    #[test]
    fn ndarray_round_trips_and_checks_sizes() {
        let v = f32_ndarray(&[2, 3], &[1.0, -2.0, 3.5, 0.25, 7.0, -0.5]);
        let bytes = encode(&v);
        let d = decode(&bytes).unwrap();
        let a = ndarray(&d, "x").unwrap();
        assert_eq!((a.dtype, a.shape.clone(), a.data.len()), ("<f4", vec![2, 3], 24));

        let short = array_msg("<f8", &[3], &[0; 16]);
        let e = ndarray(&decode(&short).unwrap(), "observation/state").unwrap_err();
        assert!(e.contains("observation/state") && e.contains("needs 24 bytes, data has 16"), "{e}");
        // A shape whose product overflows usize is an error, not a panic or an allocation.
        let huge = array_msg("|u1", &[u64::MAX, u64::MAX, 3], &[0; 3]);
        let e = ndarray(&decode(&huge).unwrap(), "img").unwrap_err();
        assert!(e.contains("more than usize::MAX"), "{e}");
        let bad_dtype = array_msg("|O", &[1], &[0]);
        assert!(ndarray(&decode(&bad_dtype).unwrap(), "img").unwrap_err().contains("unknown dtype"));
    }

    #[test]
    fn float_vectors_in_both_byte_orders() {
        let xs = [0.5f64, -1.25, 3.0];
        let le: Vec<u8> = xs.iter().flat_map(|x| x.to_le_bytes()).collect();
        let be: Vec<u8> = xs.iter().flat_map(|x| (*x as f32).to_be_bytes()).collect();
        assert_eq!(float_vector(&decode(&array_msg("<f8", &[3], &le)).unwrap(), "s").unwrap(), xs);
        assert_eq!(float_vector(&decode(&array_msg(">f4", &[3], &be)).unwrap(), "s").unwrap(), xs);
        let e = float_vector(&decode(&array_msg("<i8", &[3], &le[..24])).unwrap(), "s").unwrap_err();
        assert!(e.contains("not float32 or float64"), "{e}");
    }

    #[test]
    fn malformed_and_trailing_bytes_are_errors() {
        assert!(decode(&[0x92, 0x01]).unwrap_err().contains("malformed"));
        assert!(decode(&[0x90, 0x90]).unwrap_err().contains("1 bytes after"));
        // An array header claiming 2^32 − 1 elements with none present: an error, no allocation.
        assert!(decode(&[0xdd, 0xff, 0xff, 0xff, 0xff]).is_err());
        // Nesting past MAX_DEPTH (a valid message otherwise).
        let mut deep = vec![0x91; 100];
        deep.push(0xc0);
        assert!(decode(&deep).unwrap_err().contains("depth"), "{}", decode(&deep).unwrap_err());
    }
}
