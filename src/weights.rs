//! Checked loading of safetensors weights: every key the model asks for must exist with the
//! right shape and dtype, every key in the file must be used, and any mismatch is an error that
//! names the file and the key. Also file hashing.
use std::collections::{HashMap, HashSet};
use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use candle_core::safetensors::MmapedSafetensors;
use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::VarBuilder;
use sha2::{Digest, Sha256};

use crate::error::{Error, Result};

/// sha256 of a file, lower-case hex.
pub fn sha256_file(path: &Path) -> Result<String> {
    let mut f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut hasher = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf).map_err(|e| Error::io(path, e))?;
        if n == 0 {
            break;
        }
        hasher.update(&buf[..n]);
    }
    Ok(hex::encode(hasher.finalize()))
}

/// Verifies a file's sha256.
pub fn verify_sha256(path: &Path, expected: &str) -> Result<()> {
    let found = sha256_file(path)?;
    if found != expected {
        return Err(Error::HashMismatch {
            path: path.to_path_buf(),
            expected: expected.to_string(),
            found,
        });
    }
    Ok(())
}

/// All tensors of a safetensors file, on the CPU.
pub fn load_tensors(path: &Path) -> Result<HashMap<String, Tensor>> {
    candle_core::safetensors::load(path, &Device::Cpu).map_err(|e| Error::Safetensors {
        path: path.to_path_buf(),
        message: e.to_string(),
    })
}

/// Writes tensors to a safetensors file atomically (temporary file, then rename).
pub fn save_tensors(tensors: &HashMap<String, Tensor>, path: &Path) -> Result<()> {
    if let Some(p) = path.parent() {
        std::fs::create_dir_all(p).map_err(|e| Error::io(p, e))?;
    }
    let tmp = path.with_extension("part");
    candle_core::safetensors::save(tensors, &tmp).map_err(|e| Error::Safetensors {
        path: tmp.clone(),
        message: e.to_string(),
    })?;
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
}

struct CheckedBackend {
    path: PathBuf,
    st: MmapedSafetensors,
    keys: HashSet<String>,
    used: Mutex<HashSet<String>>,
    first_error: Mutex<Option<Error>>,
}

impl CheckedBackend {
    fn fail(&self, e: Error) -> candle_core::Error {
        let msg = e.to_string();
        if let Ok(mut slot) = self.first_error.lock() {
            if slot.is_none() {
                *slot = Some(e);
            }
        }
        candle_core::Error::Msg(msg)
    }
}

/// The backend handed to `VarBuilder`: shares the usage record with `CheckedWeights`.
struct Shared(Arc<CheckedBackend>);

impl SimpleBackend for Shared {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _h: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let t = self.get_unchecked(name, dtype, dev)?;
        if t.dims() != s.dims() {
            return Err(self.0.fail(Error::ShapeMismatch {
                path: self.0.path.clone(),
                key: name.to_string(),
                expected: s.dims().to_vec(),
                found: t.dims().to_vec(),
            }));
        }
        Ok(t)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        if !self.0.keys.contains(name) {
            return Err(self.0.fail(Error::MissingKey {
                path: self.0.path.clone(),
                key: name.to_string(),
            }));
        }
        let view = self.0.st.get(name)?;
        if view.dtype() != safetensors::Dtype::F32 {
            return Err(self.0.fail(Error::DtypeMismatch {
                path: self.0.path.clone(),
                key: name.to_string(),
                found: format!("{:?}", view.dtype()),
            }));
        }
        if let Ok(mut used) = self.0.used.lock() {
            used.insert(name.to_string());
        }
        self.0.st.load(name, dev)?.to_dtype(dtype)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.0.keys.contains(name)
    }
}

/// A safetensors file opened for checked loading.
pub struct CheckedWeights {
    backend: Arc<CheckedBackend>,
}

impl CheckedWeights {
    /// Memory-maps `path`; a file that is not valid safetensors is an error naming it.
    pub fn open(path: &Path) -> Result<Self> {
        if !path.is_file() {
            return Err(Error::io(
                path,
                std::io::Error::new(std::io::ErrorKind::NotFound, "weights file not found"),
            ));
        }
        // SAFETY: the file is opened read-only; the model files are not modified while loaded.
        let st = unsafe { MmapedSafetensors::new(path) }.map_err(|e| Error::Safetensors {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        let keys = st.tensors().into_iter().map(|(k, _)| k).collect();
        Ok(Self {
            backend: Arc::new(CheckedBackend {
                path: path.to_path_buf(),
                st,
                keys,
                used: Mutex::new(HashSet::new()),
                first_error: Mutex::new(None),
            }),
        })
    }

    /// A `VarBuilder` reading from this file.
    pub fn var_builder(&self, device: &Device) -> VarBuilder<'static> {
        VarBuilder::from_backend(
            Box::new(Shared(self.backend.clone())),
            DType::F32,
            device.clone(),
        )
    }

    /// Runs `build` against the file, then checks that every key in the file was used.
    /// Errors from missing keys or wrong shapes come back as the typed error naming the key.
    /// Keys in `ignored` may be present without being used (buffers, unused heads).
    pub fn load<T>(
        &self,
        device: &Device,
        ignored: &[&str],
        build: impl FnOnce(VarBuilder<'static>) -> candle_core::Result<T>,
    ) -> Result<T> {
        let out = build(self.var_builder(device));
        let b = &self.backend;
        let out = match out {
            Ok(v) => v,
            Err(e) => {
                let recorded = b.first_error.lock().ok().and_then(|mut s| s.take());
                return Err(recorded.unwrap_or(Error::Candle(e)));
            }
        };
        let used = b.used.lock().map(|u| u.clone()).unwrap_or_default();
        let mut unexpected: Vec<&String> = b
            .keys
            .iter()
            .filter(|k| !used.contains(*k) && !ignored.contains(&k.as_str()))
            .collect();
        unexpected.sort();
        if let Some(key) = unexpected.first() {
            return Err(Error::UnexpectedKey {
                path: b.path.clone(),
                key: (*key).clone(),
            });
        }
        Ok(out)
    }

    pub fn path(&self) -> &Path {
        &self.backend.path
    }
}
