//! Reading input files with limits: only regular files (a FIFO, socket or device would block or
//! never end, so they are refused from their metadata before anything opens them), at most a
//! given number of bytes, with errors that name the file and the limit.

use std::io::Read;
use std::path::Path;

use crate::error::{Error, Result};

/// Refuses anything but a regular file (symlinks are followed: what they point to counts).
pub fn check_regular_file(path: &Path, what: &str) -> Result<std::fs::Metadata> {
    let m = std::fs::metadata(path).map_err(|e| Error::io(path, e))?;
    if m.is_dir() {
        return Err(Error::Input(format!("{what} {}: is a directory, expected a file", path.display())));
    }
    if !m.is_file() {
        return Err(Error::Input(format!(
            "{what} {}: is not a regular file (a FIFO, socket or device); inputs must be files",
            path.display()
        )));
    }
    Ok(m)
}

/// The whole file, refused when it is not a regular file or holds more than `max` bytes.
pub fn read_bounded(path: &Path, max: u64, what: &str) -> Result<Vec<u8>> {
    let m = check_regular_file(path, what)?;
    if m.len() > max {
        return Err(Error::Input(format!("{what} {}: {} bytes, above the limit of {max} bytes", path.display(), m.len())));
    }
    let f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    // The file may have been swapped or grown since the metadata call: check the opened file
    // and never read more than `max + 1` bytes.
    let fm = f.metadata().map_err(|e| Error::io(path, e))?;
    if !fm.is_file() {
        return Err(Error::Input(format!("{what} {}: is not a regular file", path.display())));
    }
    let mut out = Vec::with_capacity(fm.len().min(max) as usize);
    f.take(max.saturating_add(1)).read_to_end(&mut out).map_err(|e| Error::io(path, e))?;
    if out.len() as u64 > max {
        return Err(Error::Input(format!("{what} {}: more than the limit of {max} bytes", path.display())));
    }
    Ok(out)
}

/// As `read_bounded`, as UTF-8 text.
pub fn read_text_bounded(path: &Path, max: u64, what: &str) -> Result<String> {
    let b = read_bounded(path, max, what)?;
    String::from_utf8(b).map_err(|e| Error::Input(format!("{what} {}: not UTF-8 text ({e})", path.display())))
}

/// Largest JSON document read from a bundle or checkpoint (manifests, configs, tokenizers:
/// Qwen's tokenizer.json is about 11 MB).
pub const MAX_JSON_BYTES: u64 = 256 << 20;

/// Largest golden / `.npy` file read whole into memory.
pub const MAX_ARRAY_FILE_BYTES: u64 = 8 << 30;

/// Checks before a run that an output file can be written: its directory exists (or can be
/// made) and it is not one of `inputs` (compared after resolving symlinks), so a long
/// inference never ends in a write error or overwrites what it read.
pub fn check_output_path(path: &Path, what: &str, inputs: &[&Path]) -> Result<()> {
    if path.as_os_str().is_empty() {
        return Err(Error::Input(format!("{what}: empty path")));
    }
    if let Ok(m) = std::fs::metadata(path) {
        if m.is_dir() {
            return Err(Error::Input(format!("{what} {}: is a directory, expected a file path", path.display())));
        }
        if !m.is_file() {
            return Err(Error::Input(format!("{what} {}: exists and is not a regular file", path.display())));
        }
    }
    let target = resolve(path)?;
    for i in inputs {
        if let Ok(c) = std::fs::canonicalize(i) {
            if c == target {
                return Err(Error::Input(format!(
                    "{what} {}: is also an input ({}); refusing to overwrite it",
                    path.display(),
                    i.display()
                )));
            }
        }
    }
    let parent = target.parent().unwrap_or(Path::new("/"));
    let existing = parent.ancestors().find(|a| a.exists()).unwrap_or(Path::new("/"));
    let pm = std::fs::metadata(existing).map_err(|e| Error::io(existing, e))?;
    if !pm.is_dir() {
        return Err(Error::Input(format!("{what} {}: {} is not a directory", path.display(), existing.display())));
    }
    Ok(())
}

/// Checks before a run that an output directory can be made or written into.
pub fn check_output_dir(path: &Path, what: &str) -> Result<()> {
    match std::fs::metadata(path) {
        Ok(m) if !m.is_dir() => Err(Error::Input(format!("{what} {}: exists and is not a directory", path.display()))),
        Ok(_) => Ok(()),
        Err(_) => {
            let abs = std::path::absolute(path).map_err(|e| Error::io(path, e))?;
            let existing = abs.ancestors().find(|a| a.exists()).unwrap_or(Path::new("/"));
            if !existing.is_dir() {
                return Err(Error::Input(format!("{what} {}: {} is not a directory", path.display(), existing.display())));
            }
            Ok(())
        }
    }
}

/// `sgwam run`'s output locations, checked before the bundle loads: the chunk JSON at `out`
/// and its actions `.npy` beside it (an `out` ending in `.npy` would make both one file, so it
/// is refused), the foresight and video directories; none may be one of `inputs`. Returns the
/// (JSON, npy) paths.
pub fn check_run_outputs(
    out: Option<&Path>,
    foresight_dir: Option<&Path>,
    video_dir: Option<&Path>,
    inputs: &[&Path],
) -> Result<Option<(std::path::PathBuf, std::path::PathBuf)>> {
    if let Some(d) = foresight_dir {
        check_output_dir(d, "--save-foresight")?;
    }
    if let Some(d) = video_dir {
        check_output_dir(d, "--save-video")?;
    }
    let Some(out) = out else { return Ok(None) };
    if out.extension().is_some_and(|e| e.eq_ignore_ascii_case("npy")) {
        return Err(Error::Input(format!(
            "--out {}: is the JSON path (the actions .npy is written beside it with the same stem); give e.g. {}",
            out.display(),
            out.with_extension("json").display()
        )));
    }
    let npy = out.with_extension("npy");
    check_output_path(out, "--out", inputs)?;
    check_output_path(&npy, "--out (actions .npy)", inputs)?;
    Ok(Some((out.to_path_buf(), npy)))
}

/// `path` made absolute with symlinks resolved as far as it exists (the missing tail appended),
/// so that two spellings of one location compare equal.
pub fn resolve(path: &Path) -> Result<std::path::PathBuf> {
    let abs = std::path::absolute(path).map_err(|e| Error::io(path, e))?;
    let mut tail = vec![];
    let mut cur = abs.as_path();
    loop {
        if let Ok(c) = std::fs::canonicalize(cur) {
            let mut out = c;
            for t in tail.iter().rev() {
                out.push(t);
            }
            return Ok(out);
        }
        match (cur.parent(), cur.file_name()) {
            (Some(p), Some(n)) => {
                tail.push(n.to_os_string());
                cur = p;
            }
            _ => return Ok(abs),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn refuses_devices_and_sizes() {
        let e = read_bounded(Path::new("/dev/zero"), 10, "image").unwrap_err().to_string();
        assert!(e.contains("not a regular file"), "{e}");
        let dir = std::env::temp_dir().join(format!("sgwam_io_limits_{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("a.bin");
        std::fs::write(&f, [7u8; 100]).unwrap();
        assert_eq!(read_bounded(&f, 100, "x").unwrap().len(), 100);
        let e = read_bounded(&f, 99, "x").unwrap_err().to_string();
        assert!(e.contains("above the limit of 99"), "{e}");
        assert!(read_bounded(&dir, 99, "x").unwrap_err().to_string().contains("is a directory"));
        let e = check_output_path(&f, "--out", &[f.as_path()]).unwrap_err().to_string();
        assert!(e.contains("is also an input"), "{e}");
        assert!(check_output_path(&dir.join("new.json"), "--out", &[]).is_ok());
        assert!(check_output_path(&f.join("below_a_file.json"), "--out", &[]).is_err());
        let canon = std::fs::canonicalize(&dir).unwrap();
        assert_eq!(resolve(&dir.join("later/b.json")).unwrap(), canon.join("later/b.json"));
        let e = check_run_outputs(Some(&dir.join("x.npy")), None, None, &[]).unwrap_err().to_string();
        assert!(e.contains("x.json"), "{e}");
        let (j, n) = check_run_outputs(Some(&dir.join("chunk.json")), None, None, &[]).unwrap().unwrap();
        assert_eq!(
            (j.file_name().unwrap(), n.file_name().unwrap()),
            (std::ffi::OsStr::new("chunk.json"), std::ffi::OsStr::new("chunk.npy"))
        );
        assert!(check_run_outputs(None, Some(&f), None, &[]).is_err(), "a file as --save-foresight");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
