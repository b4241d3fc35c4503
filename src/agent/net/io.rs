//! The safetensors file of a network: its weights and, for a checkpoint, Adam's state. Every
//! tensor is checked as it is read (name, shape, finiteness), so a file that is not exactly a
//! network of the expected shape with usable values is refused with the tensor named.

use super::super::{AgentError, Result};
use super::{NetConfig, QNet};
use crate::nn::optim::{Adam, AdamConfig};
use candle_core::{DType, Device, Tensor, Var};
use std::collections::{HashMap, HashSet};
use std::path::Path;

impl QNet {
    /// Writes the weights (and, if given, the Adam state) to a safetensors file, atomically
    /// (temporary file + rename). Keys: the parameter names, `adam.m.<name>`, `adam.v.<name>`,
    /// `adam.step` (i64) and `adam.hyper` (f64: lr, beta1, beta2, eps).
    pub(crate) fn save(&self, path: &Path, opt: Option<&Adam>) -> Result<()> {
        let names = self.param_names();
        let params = self.parameters();
        let mut map: HashMap<String, Tensor> = HashMap::new();
        for (name, p) in names.iter().zip(&params) {
            map.insert(name.clone(), p.as_tensor().to_dtype(DType::F32)?);
        }
        if let Some(opt) = opt {
            let (m, v) = opt.moments();
            if m.len() != params.len() {
                return Err(AgentError::Config(
                    "Adam state belongs to another network".into(),
                ));
            }
            for ((name, p), (m, v)) in names.iter().zip(&params).zip(m.iter().zip(v)) {
                map.insert(
                    format!("adam.m.{name}"),
                    Tensor::from_slice(m, p.shape(), &Device::Cpu)?,
                );
                map.insert(
                    format!("adam.v.{name}"),
                    Tensor::from_slice(v, p.shape(), &Device::Cpu)?,
                );
            }
            map.insert(
                "adam.step".into(),
                Tensor::from_vec(vec![opt.steps() as i64], 1, &Device::Cpu)?,
            );
            let c = opt.config();
            map.insert(
                "adam.hyper".into(),
                Tensor::from_vec(vec![c.lr, c.beta1, c.beta2, c.eps], 4, &Device::Cpu)?,
            );
        }
        let tmp = path.with_extension("safetensors.tmp");
        candle_core::safetensors::save(&map, &tmp).map_err(|e| AgentError::Checkpoint {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        std::fs::rename(&tmp, path).map_err(|e| AgentError::Io {
            path: path.to_path_buf(),
            source: e,
        })
    }

    /// Reads a file written by [`QNet::save`] into a network of shape `cfg`, with the Adam state
    /// when the file has one. Every tensor must be present with the shape `cfg` implies, and
    /// nothing else may be in the file, so a checkpoint of another configuration is refused
    /// with the first differing tensor named. Every value must be finite: a NaN or infinite
    /// weight (a corrupt file, a diverged run) would otherwise be acted on without a word, so
    /// the file is refused with the tensor named.
    pub fn load(cfg: NetConfig, path: &Path) -> Result<(QNet, Option<Adam>)> {
        cfg.validate()?;
        let err = |message: String| AgentError::Checkpoint {
            path: path.to_path_buf(),
            message,
        };
        let map =
            candle_core::safetensors::load(path, &Device::Cpu).map_err(|e| err(e.to_string()))?;
        let specs = cfg.param_specs();
        let has_adam = map.contains_key("adam.step");
        let mut expected: HashSet<String> = specs.iter().map(|s| s.name.clone()).collect();
        if has_adam {
            for s in &specs {
                expected.insert(format!("adam.m.{}", s.name));
                expected.insert(format!("adam.v.{}", s.name));
            }
            expected.insert("adam.step".into());
            expected.insert("adam.hyper".into());
        }
        let mut unexpected: Vec<&String> = map.keys().filter(|k| !expected.contains(*k)).collect();
        unexpected.sort();
        if let Some(k) = unexpected.first() {
            return Err(err(format!(
                "unexpected tensor {k:?} (written for another network?)"
            )));
        }
        let get = |name: &str, shape: &[usize]| -> Result<Tensor> {
            let t = map
                .get(name)
                .ok_or_else(|| err(format!("missing tensor {name:?}")))?;
            if t.dims() != shape {
                return Err(err(format!(
                    "tensor {name:?} has shape {:?} but the config {cfg:?} expects {shape:?}",
                    t.dims()
                )));
            }
            let t = t.to_dtype(DType::F32)?;
            if let Some((index, value)) = first_non_finite(&t)? {
                return Err(err(format!(
                    "tensor {name:?} holds a non-finite value ({value} at flat index {index}): \
                     the file is corrupt or training diverged"
                )));
            }
            Ok(t)
        };
        let mut params = Vec::new();
        for s in &specs {
            params.push(Var::from_tensor(&get(&s.name, &s.shape)?)?);
        }
        let net = QNet::from_parameters(cfg.clone(), DType::F32, params)?;
        let adam = if has_adam {
            let mut m = Vec::new();
            let mut v = Vec::new();
            for s in &specs {
                m.push(
                    get(&format!("adam.m.{}", s.name), &s.shape)?
                        .flatten_all()?
                        .to_vec1::<f32>()?,
                );
                v.push(
                    get(&format!("adam.v.{}", s.name), &s.shape)?
                        .flatten_all()?
                        .to_vec1::<f32>()?,
                );
            }
            let step = map
                .get("adam.step")
                .map(|t| t.to_dtype(DType::I64)?.to_vec1::<i64>())
                .transpose()?;
            let hyper = map
                .get("adam.hyper")
                .map(|t| t.to_dtype(DType::F64)?.to_vec1::<f64>())
                .transpose()?;
            match (step.as_deref(), hyper.as_deref()) {
                (Some(&[step]), Some(&[lr, beta1, beta2, eps])) if step >= 0 => Some(
                    Adam::from_parts(
                        AdamConfig {
                            lr,
                            beta1,
                            beta2,
                            eps,
                        },
                        step as u64,
                        m,
                        v,
                    )
                    .map_err(|e| err(e.to_string()))?,
                ),
                _ => return Err(err("adam.step / adam.hyper are malformed".into())),
            }
        } else {
            None
        };
        Ok((net, adam))
    }
}

/// The first non-finite value of an f32 tensor and its flat index, if any.
fn first_non_finite(t: &Tensor) -> Result<Option<(usize, f32)>> {
    let values = t.flatten_all()?.to_vec1::<f32>()?;
    Ok(values.into_iter().enumerate().find(|(_, v)| !v.is_finite()))
}

#[cfg(test)]
mod tests {
    use super::super::tests::{batch, flat_params, frames, tiny};
    use super::*;
    use std::path::PathBuf;

    /// A fresh, empty folder for one test.
    fn scratch(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("fovea-net-io-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn checkpoint_round_trip_resumes_training_exactly() {
        let cfg = NetConfig {
            dropout: 0.5,
            ..tiny(8)
        };
        let dir = scratch("round-trip");
        let path = dir.join("net.safetensors");
        let s = frames(&cfg, 4, 50);
        let ns = frames(&cfg, 4, 51);
        let b = batch(&s, &ns, cfg.actions);

        let mut online = QNet::new(cfg.clone(), 1).unwrap();
        let mut target = QNet::new(cfg.clone(), 1).unwrap();
        target.copy_from(&online).unwrap();
        let mut opt = online
            .adam(AdamConfig {
                lr: 1e-3,
                ..AdamConfig::default()
            })
            .unwrap();
        let mut rng = crate::rng::episode_rng(1, "agent-test-train", 0);
        online.train_step(&target, &b, &mut opt, &mut rng).unwrap();
        online.save(&path, Some(&opt)).unwrap();
        let mut rng_resumed = rng.clone();

        let (mut loaded, opt_loaded) = QNet::load(cfg.clone(), &path).unwrap();
        let mut opt_loaded = opt_loaded.unwrap();
        assert_eq!(opt_loaded.steps(), 1);
        assert_eq!(opt_loaded.config(), opt.config());
        assert_eq!(flat_params(&loaded), flat_params(&online));

        let a = online.train_step(&target, &b, &mut opt, &mut rng).unwrap();
        let c = loaded
            .train_step(&target, &b, &mut opt_loaded, &mut rng_resumed)
            .unwrap();
        assert_eq!(a, c);
        assert_eq!(flat_params(&loaded), flat_params(&online));

        // Weights only: no Adam state comes back.
        online.save(&path, None).unwrap();
        assert!(QNet::load(cfg.clone(), &path).unwrap().1.is_none());

        // Another configuration is refused, naming the tensor and both shapes.
        let err = QNet::load(
            NetConfig {
                actions: 5,
                ..cfg.clone()
            },
            &path,
        )
        .unwrap_err()
        .to_string();
        assert!(
            err.contains("output.weight") && err.contains("[4, 3]") && err.contains("[4, 5]"),
            "{err}"
        );
        let err = QNet::load(
            NetConfig {
                resolution: 16,
                ..cfg.clone()
            },
            &path,
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("dense1.weight"), "{err}");
        assert!(QNet::load(cfg, &dir.join("missing.safetensors")).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_model_with_a_nan_weight_is_refused_naming_the_file_and_the_tensor() {
        let cfg = tiny(8);
        let net = QNet::new(cfg.clone(), 1).unwrap();
        let dir = scratch("nan-weight");
        let good = dir.join("model.safetensors");
        net.save(&good, None).unwrap();
        assert!(QNet::load(cfg.clone(), &good).is_ok());
        let mut map = candle_core::safetensors::load(&good, &Device::Cpu).unwrap();
        let w = &map["dense2.weight"];
        let mut v = w.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        v[3] = f32::NAN;
        let bad = Tensor::from_vec(v, w.shape(), &Device::Cpu).unwrap();
        map.insert("dense2.weight".into(), bad);
        let path = dir.join("corrupt.safetensors");
        candle_core::safetensors::save(&map, &path).unwrap();
        let err = QNet::load(cfg, &path).unwrap_err().to_string();
        std::fs::remove_dir_all(&dir).unwrap();
        assert!(
            err.contains(&path.display().to_string())
                && err.contains("\"dense2.weight\"")
                && err.contains("non-finite")
                && err.contains("index 3"),
            "{err}"
        );
    }

    #[test]
    fn a_checkpoint_with_an_infinite_adam_moment_is_refused() {
        let cfg = tiny(8);
        let net = QNet::new(cfg.clone(), 1).unwrap();
        let opt = net.adam(AdamConfig::default()).unwrap();
        let dir = scratch("inf-moment");
        let good = dir.join("online.safetensors");
        net.save(&good, Some(&opt)).unwrap();
        assert!(QNet::load(cfg.clone(), &good).unwrap().1.is_some());
        let mut map = candle_core::safetensors::load(&good, &Device::Cpu).unwrap();
        let name = "adam.v.conv1.bias";
        let v = &map[name];
        let inf = Tensor::full(f32::INFINITY, v.shape(), &Device::Cpu).unwrap();
        map.insert(name.into(), inf);
        let path = dir.join("corrupt.safetensors");
        candle_core::safetensors::save(&map, &path).unwrap();
        let err = QNet::load(cfg, &path).unwrap_err().to_string();
        std::fs::remove_dir_all(&dir).unwrap();
        assert!(err.contains(name) && err.contains("non-finite"), "{err}");
    }
}
