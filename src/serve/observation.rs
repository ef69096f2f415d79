//! One request message → a policy `Observation`, or a message naming the key that is wrong.
//!
//! Keys are looked up flat (`observation/image`, as openpi's LIBERO and DROID clients send them)
//! or as a `/`-path into nested maps (`{"images": {"cam_high": ..}}` for `images/cam_high`).
//! Images are uint8 HWC of any size and are resized to the served size, so every request runs
//! the graphs compiled at warm-up; the state is a float32/float64 vector.

use rmpv::ValueRef;

use super::keys::KeyMap;
use super::protocol::{self, get, key_str, kind, ndarray};
use crate::policy::Observation;
use crate::rgb_image::RgbImage;

/// The longest image side accepted (a frame bigger than this is a client bug, not a camera).
pub const MAX_IMAGE_SIDE: usize = 8192;
/// The longest instruction accepted, in bytes (the planner compiles a graph per prompt length).
pub const MAX_PROMPT_BYTES: usize = 2048;

/// What a request must match.
pub struct Expect<'a> {
    pub keys: &'a KeyMap,
    pub state_dim: usize,
    /// (height, width) every image is resized to.
    pub image_size: (usize, usize),
}

/// The value at `key`: the flat key, else a `/`-path through nested maps.
fn lookup<'a>(map: &'a [(ValueRef<'a>, ValueRef<'a>)], key: &str) -> Option<&'a ValueRef<'a>> {
    if let Some(v) = get(map, key) {
        return Some(v);
    }
    key.match_indices('/').find_map(|(i, _)| match get(map, &key[..i]) {
        Some(ValueRef::Map(inner)) => lookup(inner, &key[i + 1..]),
        _ => None,
    })
}

/// Every `(path, value)` of the message, nested maps flattened with `/` (numpy arrays are leaves).
fn leaves<'a>(prefix: &str, map: &'a [(ValueRef<'a>, ValueRef<'a>)], out: &mut Vec<(String, &'a ValueRef<'a>)>) {
    for (k, v) in map {
        let Some(k) = key_str(k) else { continue };
        let path = if prefix.is_empty() { k.to_string() } else { format!("{prefix}/{k}") };
        match v {
            ValueRef::Map(inner) if get(inner, "__ndarray__").is_none() && get(inner, "__npgeneric__").is_none() => {
                leaves(&path, inner, out)
            }
            _ => out.push((path, v)),
        }
    }
}

fn image(v: &ValueRef, key: &str, size: (usize, usize)) -> Result<RgbImage, String> {
    let a = ndarray(v, key)?;
    if !matches!(a.dtype, "|u1" | "<u1" | ">u1") {
        return Err(format!("{key}: image dtype is {}, expected uint8 (|u1)", a.dtype));
    }
    let [h, w, 3] = a.shape[..] else { return Err(format!("{key}: image shape {}, expected uint8 [H, W, 3] (HWC)", a.shape_str())) };
    if h == 0 || w == 0 {
        return Err(format!("{key}: empty image {}", a.shape_str()));
    }
    if h > MAX_IMAGE_SIDE || w > MAX_IMAGE_SIDE {
        return Err(format!("{key}: image {h}×{w} is larger than {MAX_IMAGE_SIDE} pixels a side"));
    }
    let (th, tw) = size;
    let data = if (h, w) == (th, tw) {
        a.data.to_vec()
    } else {
        let src = image::ImageBuffer::<image::Rgb<u8>, &[u8]>::from_raw(w as u32, h as u32, a.data)
            .ok_or_else(|| format!("{key}: image {h}×{w} does not match its {} bytes", a.data.len()))?;
        image::imageops::resize(&src, tw as u32, th as u32, image::imageops::FilterType::Triangle).into_raw()
    };
    RgbImage::new(th, tw, data).map_err(|e| format!("{key}: {e}"))
}

/// The observation in `msg`.
pub fn observation(msg: &ValueRef, ex: &Expect) -> Result<Observation, String> {
    let ValueRef::Map(map) = msg else { return Err(format!("expected a msgpack map of observations, got {}", kind(msg))) };
    let keys = ex.keys;
    let missing = |what: &str, key: &str| format!("missing key {key:?} ({what})");

    let mut images = vec![];
    for (cam, key) in &keys.images {
        let v = lookup(map, key).ok_or_else(|| missing(&format!("camera {cam}"), key))?;
        images.push((cam.clone(), image(v, key, ex.image_size)?));
    }
    // An image under a key no camera reads: a client expecting another camera set.
    let mut all = vec![];
    leaves("", map, &mut all);
    for (path, v) in all {
        let read = keys.images.iter().any(|(_, k)| *k == path) || keys.ignore.contains(&path);
        if !read && ndarray(v, &path).is_ok_and(|a| a.dtype.ends_with("u1") && a.shape.len() == 3) {
            return Err(format!(
                "{path}: an image for an unknown camera; this bundle reads {} (map it with --key image.CAMERA={path} or --key ignore={path})",
                keys.describe_images()
            ));
        }
    }

    let mut state = vec![];
    for key in &keys.state {
        let v = lookup(map, key).ok_or_else(|| missing("the robot state", key))?;
        let part = protocol::float_vector(v, key)?;
        if let Some(i) = part.iter().position(|x| !x.is_finite() || x.abs() > f32::MAX as f64) {
            return Err(format!("{key}[{i}] is {}: the state must be finite float32", part[i]));
        }
        state.extend(part);
    }
    if state.len() != ex.state_dim {
        return Err(format!("{}: state has {} values, the bundle expects {}", keys.state.join(" + "), state.len(), ex.state_dim));
    }

    let pv = lookup(map, &keys.prompt).ok_or_else(|| missing("the instruction", &keys.prompt))?;
    let prompt = protocol::text(pv, &keys.prompt)?;
    if prompt.trim().is_empty() {
        return Err(format!("{}: empty instruction", keys.prompt));
    }
    if prompt.len() > MAX_PROMPT_BYTES {
        return Err(format!("{}: instruction of {} bytes, at most {MAX_PROMPT_BYTES}", keys.prompt, prompt.len()));
    }
    Ok(Observation { images, state: state.into_iter().map(|x| x as f32).collect(), instruction: prompt.to_string() })
}

#[cfg(test)]
mod tests {
    use rmpv::Value;

    use super::*;
    use crate::serve::protocol::{decode, encode, map};

    fn u8_image(h: usize, w: usize) -> Value {
        let bin = |k: &str| Value::Binary(k.as_bytes().to_vec());
        Value::Map(vec![
            (bin("__ndarray__"), Value::Boolean(true)),
            (bin("data"), Value::Binary((0..h * w * 3).map(|i| (i * 7 % 251) as u8).collect())),
            (bin("dtype"), Value::from("|u1")),
            (bin("shape"), Value::Array(vec![Value::from(h as u64), Value::from(w as u64), Value::from(3u64)])),
        ])
    }

    fn keys() -> KeyMap {
        KeyMap::new(&["image".into(), "wrist_image".into()], None, &[]).unwrap()
    }

    #[test]
    fn nested_keys_resize_and_unknown_cameras() {
        let ex = Expect { keys: &keys(), state_dim: 2, image_size: (32, 48) };
        let msg = |extra: Vec<(&str, Value)>| {
            let mut obs = vec![
                ("image", u8_image(20, 30)),
                ("wrist_image", u8_image(32, 48)),
                ("state", Value::Array(vec![Value::from(0.5), Value::from(-1.0)])),
            ];
            obs.extend(extra);
            encode(&map(vec![("observation", map(obs)), ("prompt", Value::from("pick up the cup"))]))
        };
        let bytes = msg(vec![]);
        let o = observation(&decode(&bytes).unwrap(), &ex).unwrap();
        assert_eq!(
            o.images.iter().map(|(c, im)| (c.as_str(), im.h, im.w)).collect::<Vec<_>>(),
            [("image", 32, 48), ("wrist_image", 32, 48)]
        );
        assert_eq!((o.state, o.instruction.as_str()), (vec![0.5, -1.0], "pick up the cup"));

        let bytes = msg(vec![("side_image", u8_image(8, 8))]);
        let e = observation(&decode(&bytes).unwrap(), &ex).err().expect("an unknown camera is an error");
        assert!(e.starts_with("observation/side_image: an image for an unknown camera"), "{e}");
        let ignoring = KeyMap::new(&["image".into(), "wrist_image".into()], None, &["ignore=observation/side_image".into()]).unwrap();
        assert!(observation(&decode(&bytes).unwrap(), &Expect { keys: &ignoring, ..ex }).is_ok());
    }

    /// Truncated and bit-flipped requests: each is an observation or an error, never a panic.
    #[test]
    fn mutated_requests_never_panic() {
        let keys = keys();
        let ex = Expect { keys: &keys, state_dim: 2, image_size: (4, 4) };
        let good = encode(&map(vec![
            ("observation/image", u8_image(2, 3)),
            ("observation/wrist_image", u8_image(3, 2)),
            ("observation/state", Value::Array(vec![Value::from(0.5), Value::from(-1.0)])),
            ("prompt", Value::from("stack the cups")),
        ]));
        assert!(observation(&decode(&good).unwrap(), &ex).is_ok());
        let mut rng = crate::tensor::Rng::new(17);
        let (mut ok, mut errors) = (0, 0);
        for cut in 0..good.len() {
            assert!(decode(&good[..cut]).and_then(|v| observation(&v, &ex)).is_err(), "a request cut at {cut} was accepted");
        }
        for _ in 0..20_000 {
            let mut m = good.clone();
            for _ in 0..1 + rng.below(3) {
                let i = rng.below(m.len());
                m[i] ^= 1 << rng.below(8);
            }
            match decode(&m).and_then(|v| observation(&v, &ex)) {
                Ok(_) => ok += 1,
                Err(e) => {
                    assert!(!e.is_empty());
                    errors += 1;
                }
            }
        }
        assert!(errors > 1000 && ok > 100, "mutations: {ok} accepted, {errors} errors");
    }

    #[test]
    fn a_state_of_several_keys_is_concatenated() {
        let flags = ["state=observation/joint_position,observation/gripper_position".to_string()];
        let keys = KeyMap::new(&["image".into(), "wrist_image".into()], None, &flags).unwrap();
        let ex = Expect { keys: &keys, state_dim: 3, image_size: (8, 8) };
        let msg = |gripper: Vec<Value>| {
            encode(&map(vec![
                ("observation/image", u8_image(8, 8)),
                ("observation/wrist_image", u8_image(8, 8)),
                ("observation/joint_position", Value::Array(vec![Value::from(0.25), Value::from(-0.5)])),
                ("observation/gripper_position", Value::Array(gripper)),
                ("prompt", Value::from("open the drawer")),
            ]))
        };
        let o = observation(&decode(&msg(vec![Value::from(1.0)])).unwrap(), &ex).unwrap();
        assert_eq!(o.state, [0.25, -0.5, 1.0]);
        let e = observation(&decode(&msg(vec![])).unwrap(), &ex).err().expect("2 of 3 state values");
        assert!(e.contains("observation/joint_position + observation/gripper_position: state has 2 values"), "{e}");
    }
}
