//! Which observation keys feed which policy input (docs/serve.md §2).
//!
//! Defaults follow openpi's LIBERO client: camera `C` reads `observation/C` (a bundle whose views
//! are `image` and `wrist_image` reads `observation/image` and `observation/wrist_image`), the
//! state `observation/state`, the instruction `prompt`. A bundle overrides them in
//! `sgwam.json` (`serve_keys`), a run with `--key TARGET=KEY`; the run wins. The state may be
//! several keys, concatenated in order (`observation/joint_position,observation/gripper_position`
//! for DROID's client).

use std::collections::BTreeMap;

use rmpv::Value;

use crate::bail;
use crate::bundle::manifest::ServeKeys;
use crate::error::Result;

#[derive(Clone, Debug, PartialEq)]
pub struct KeyMap {
    /// (camera, key), in the bundle's camera order.
    pub images: Vec<(String, String)>,
    /// Keys whose float vectors, concatenated, are the state.
    pub state: Vec<String>,
    pub prompt: String,
    /// Image keys no camera reads that a client may send anyway.
    pub ignore: Vec<String>,
}

impl KeyMap {
    /// The defaults for `cameras`, then the bundle's `serve_keys`, then each `--key TARGET=KEY`
    /// (`image.CAMERA`, `state`, `prompt` or `ignore`).
    pub fn new(cameras: &[String], bundle: Option<&ServeKeys>, flags: &[String]) -> Result<KeyMap> {
        let mut images: BTreeMap<&str, String> = cameras.iter().map(|c| (c.as_str(), format!("observation/{c}"))).collect();
        let mut state = vec!["observation/state".to_string()];
        let mut prompt = "prompt".to_string();
        let mut ignore = vec![];
        let mut set = |target: &str, key: &str, origin: &str| -> Result<()> {
            if key.is_empty() || (target == "state" && key.split(',').any(str::is_empty)) {
                bail!(Input, "{origin}: empty key for {target}");
            }
            match target {
                "state" => state = key.split(',').map(String::from).collect(),
                "prompt" => prompt = key.to_string(),
                "ignore" => ignore.push(key.to_string()),
                t => match t.strip_prefix("image.").and_then(|c| images.get_mut(c)) {
                    Some(k) => *k = key.to_string(),
                    None => bail!(
                        Input,
                        "{origin}: {t:?} is no target; expected image.CAMERA (cameras: {}), state, prompt or ignore",
                        cameras.join(", ")
                    ),
                },
            }
            Ok(())
        };
        if let Some(b) = bundle {
            for (cam, key) in &b.images {
                set(&format!("image.{cam}"), key, "sgwam.json serve_keys.images")?;
            }
            if let Some(k) = &b.state {
                set("state", k, "sgwam.json serve_keys.state")?;
            }
            if let Some(k) = &b.prompt {
                set("prompt", k, "sgwam.json serve_keys.prompt")?;
            }
            for k in &b.ignore {
                set("ignore", k, "sgwam.json serve_keys.ignore")?;
            }
        }
        for f in flags {
            let Some((target, key)) = f.split_once('=') else { bail!(Input, "--key {f:?}: expected TARGET=KEY") };
            set(target, key, &format!("--key {f}"))?;
        }
        let map = KeyMap { images: cameras.iter().map(|c| (c.clone(), images[c.as_str()].clone())).collect(), state, prompt, ignore };
        map.check_distinct()?;
        Ok(map)
    }

    /// No key read for two inputs (or read and ignored).
    fn check_distinct(&self) -> Result<()> {
        let mut seen: BTreeMap<&str, String> = BTreeMap::new();
        let uses = self
            .images
            .iter()
            .map(|(c, k)| (k.as_str(), format!("camera {c}")))
            .chain(self.state.iter().map(|k| (k.as_str(), "the state".to_string())))
            .chain([(self.prompt.as_str(), "the prompt".to_string())])
            .chain(self.ignore.iter().map(|k| (k.as_str(), "ignore".to_string())));
        for (key, use_) in uses {
            if let Some(prev) = seen.insert(key, use_.clone()) {
                bail!(Input, "observation key {key:?} is mapped to both {prev} and {use_}");
            }
        }
        Ok(())
    }

    /// The state's keys as `--key state=` takes them (comma-separated).
    pub fn state_keys(&self) -> String {
        self.state.join(",")
    }

    /// For the connect metadata: `{"images": {camera: key}, "state": keys, "prompt": key, "ignore": [..]}`.
    pub fn to_value(&self) -> Value {
        super::protocol::map(vec![
            ("images", super::protocol::map(self.images.iter().map(|(c, k)| (c.as_str(), Value::from(k.as_str()))).collect())),
            ("state", Value::from(self.state_keys())),
            ("prompt", Value::from(self.prompt.as_str())),
            ("ignore", Value::Array(self.ignore.iter().map(|k| Value::from(k.as_str())).collect())),
        ])
    }

    /// `image ← observation/image, wrist_image ← observation/wrist_image`, for messages.
    pub fn describe_images(&self) -> String {
        self.images.iter().map(|(c, k)| format!("{c} ← {k}")).collect::<Vec<_>>().join(", ")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cams() -> Vec<String> {
        vec!["image".into(), "wrist_image".into()]
    }

    #[test]
    fn defaults_are_the_libero_keys() {
        let m = KeyMap::new(&cams(), None, &[]).unwrap();
        let want = [("image", "observation/image"), ("wrist_image", "observation/wrist_image")];
        assert_eq!(m.images, want.map(|(c, k)| (c.to_string(), k.to_string())));
        assert_eq!((m.state_keys().as_str(), m.prompt.as_str()), ("observation/state", "prompt"));
    }

    #[test]
    fn flags_override_the_bundle() {
        let bundle = ServeKeys { state: Some("observation/joints".into()), prompt: Some("task".into()), ..Default::default() };
        let flags = ["image.wrist_image=obs/wrist".to_string(), "prompt=instruction".to_string(), "ignore=obs/side".to_string()];
        let m = KeyMap::new(&cams(), Some(&bundle), &flags).unwrap();
        assert_eq!(m.images[1].1, "obs/wrist");
        assert_eq!((m.state_keys().as_str(), m.prompt.as_str()), ("observation/joints", "instruction"));
        assert_eq!(m.ignore, ["obs/side"]);
        let droid = KeyMap::new(&cams(), None, &["state=observation/joint_position,observation/gripper_position".into()]).unwrap();
        assert_eq!(droid.state, ["observation/joint_position", "observation/gripper_position"]);
        assert!(KeyMap::new(&cams(), None, &["state=a,,b".into()]).is_err());
    }

    #[test]
    fn bad_mappings_name_the_problem() {
        let e = KeyMap::new(&cams(), None, &["image.left=obs/left".into()]).unwrap_err().to_string();
        assert!(e.contains("\"image.left\" is no target") && e.contains("image, wrist_image"), "{e}");
        let e = KeyMap::new(&cams(), None, &["state=observation/image".into()]).unwrap_err().to_string();
        assert!(e.contains("\"observation/image\" is mapped to both camera image and the state"), "{e}");
        let e = KeyMap::new(&cams(), None, &["prompt".into()]).unwrap_err().to_string();
        assert!(e.contains("expected TARGET=KEY"), "{e}");
        let bundle = ServeKeys { images: [("top".to_string(), "k".to_string())].into(), ..Default::default() };
        let e = KeyMap::new(&cams(), Some(&bundle), &[]).unwrap_err().to_string();
        assert!(e.contains("sgwam.json serve_keys.images"), "{e}");
    }
}
