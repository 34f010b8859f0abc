//! Seeded initialisation of a network's variables. candle's own `Init::var` draws from the
//! device's unseeded generator; [`seeded_var_builder`] draws each variable from a ChaCha8
//! stream chosen by the seed and the variable's name, so that the same seed gives the same
//! initial weights in any construction order.

use candle_core::{DType, Device, Shape, Tensor, Var};
use candle_nn::init::NormalOrUniform;
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder, VarMap};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// FNV-1a of a name: the stream of its variable.
fn name_stream(name: &str) -> u64 {
    physics::hash::fnv1a(name.as_bytes())
}

/// A [`VarMap`] whose new variables are drawn from seeded streams.
struct Seeded {
    varmap: VarMap,
    seed: u64,
}

/// The distribution an [`Init`] stands for on a shape: a constant, uniform on `[lo, up)`, or
/// normal with a mean and deviation (candle's definitions, `Kaiming` included).
enum Draw {
    Const(f64),
    Uniform(f64, f64),
    Normal(f64, f64),
}

fn draw_of(init: Init, shape: &Shape) -> Draw {
    match init {
        Init::Const(c) => Draw::Const(c),
        Init::Uniform { lo, up } => Draw::Uniform(lo, up),
        Init::Randn { mean, stdev } => Draw::Normal(mean, stdev),
        Init::Kaiming {
            dist,
            fan,
            non_linearity,
        } => {
            let std = non_linearity.gain() / (fan.for_shape(shape) as f64).sqrt();
            match dist {
                NormalOrUniform::Uniform => {
                    let bound = 3f64.sqrt() * std;
                    Draw::Uniform(-bound, bound)
                }
                NormalOrUniform::Normal => Draw::Normal(0.0, std),
            }
        }
    }
}

impl SimpleBackend for Seeded {
    fn get(
        &self,
        s: Shape,
        name: &str,
        h: Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let mut data = self
            .varmap
            .data()
            .lock()
            .map_err(|_| candle_core::Error::Msg("the VarMap lock is poisoned".into()))?;
        if let Some(v) = data.get(name) {
            if v.shape() != &s {
                candle_core::bail!("shape mismatch on {name}: {s:?} <> {:?}", v.shape());
            }
            return Ok(v.as_tensor().clone());
        }
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed);
        rng.set_stream(name_stream(name));
        let n = s.elem_count();
        let values: Vec<f64> = match draw_of(h, &s) {
            Draw::Const(c) => vec![c; n],
            Draw::Uniform(lo, up) => (0..n)
                .map(|_| lo + (up - lo) * rng.random::<f64>())
                .collect(),
            Draw::Normal(m, sd) => (0..n)
                .map(|_| m + sd * rng.sample::<f64, _>(StandardNormal))
                .collect(),
        };
        let t = Tensor::from_vec(values, s, dev)?.to_dtype(dtype)?;
        let var = Var::from_tensor(&t)?;
        let out = var.as_tensor().clone();
        data.insert(name.to_string(), var);
        Ok(out)
    }

    fn get_unchecked(
        &self,
        name: &str,
        _dtype: DType,
        _dev: &Device,
    ) -> candle_core::Result<Tensor> {
        candle_core::bail!("{name}: a seeded VarMap needs the shape of every variable")
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.varmap
            .data()
            .lock()
            .map(|d| d.contains_key(name))
            .unwrap_or(false)
    }
}

/// A [`VarBuilder`] that creates the variables of `varmap` (which it shares) from seeded
/// streams: the same `seed` gives bit-identical initial weights.
pub fn seeded_var_builder(
    varmap: &VarMap,
    seed: u64,
    dtype: DType,
    dev: &Device,
) -> VarBuilder<'static> {
    let backend: Box<dyn SimpleBackend> = Box::new(Seeded {
        varmap: varmap.clone(),
        seed,
    });
    VarBuilder::from_backend(backend, dtype, dev.clone())
}

/// Sets every variable of `varmap` from the safetensors file `path` (fine-tuning). A learned
/// position table (`*.pos.weight`) stored with fewer or more rows than the model's context
/// needs is resized: the stored rows are kept, and positions beyond them start as a copy of the
/// last stored row (a model trained on short episodes has learned nothing about later times;
/// its latest position is the best guess). Returns the names of the resized tables. Every other
/// variable must be stored with the model's shape.
pub fn load_resizing_positions(
    varmap: &VarMap,
    path: &std::path::Path,
) -> crate::Result<Vec<String>> {
    use crate::LearningError;
    let data = varmap
        .data()
        .lock()
        .map_err(|_| LearningError::Config("the VarMap lock is poisoned".into()))?;
    let device = match data.values().next() {
        Some(v) => v.device().clone(),
        None => return Ok(Vec::new()),
    };
    let stored = candle_core::safetensors::load(path, &device)?;
    let mut resized = Vec::new();
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for name in names {
        let var = &data[name];
        let value = stored.get(name).ok_or_else(|| {
            LearningError::Config(format!(
                "{}: no weight {name} (the model's sizes differ from the stored ones)",
                path.display()
            ))
        })?;
        let (want, got) = (var.dims().to_vec(), value.dims().to_vec());
        if want == got {
            var.set(&value.to_dtype(var.dtype())?)?;
        } else if name.ends_with(".pos.weight")
            && want.len() == 2
            && got.len() == 2
            && want[1] == got[1]
            && got[0] > 0
        {
            let keep = want[0].min(got[0]);
            let mut parts = vec![value.narrow(0, 0, keep)?];
            if want[0] > keep {
                let last = value.narrow(0, got[0] - 1, 1)?;
                parts.push(last.broadcast_as((want[0] - keep, want[1]))?.contiguous()?);
            }
            var.set(&Tensor::cat(&parts, 0)?.to_dtype(var.dtype())?)?;
            resized.push(name.clone());
        } else {
            return Err(LearningError::Config(format!(
                "{}: weight {name} is stored as {got:?}, the model needs {want:?}",
                path.display()
            )));
        }
    }
    Ok(resized)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{ModelConfig, PolicyNet};

    fn weights(seed: u64) -> Vec<(String, Vec<f32>)> {
        let vm = VarMap::new();
        PolicyNet::new(
            &ModelConfig::tiny(),
            seeded_var_builder(&vm, seed, DType::F32, &Device::Cpu),
        )
        .unwrap();
        let mut all: Vec<(String, Vec<f32>)> = vm
            .data()
            .lock()
            .unwrap()
            .iter()
            .map(|(k, v)| {
                (
                    k.clone(),
                    v.as_tensor().flatten_all().unwrap().to_vec1().unwrap(),
                )
            })
            .collect();
        all.sort_by(|a, b| a.0.cmp(&b.0));
        all
    }

    #[test]
    fn loading_resizes_position_tables_and_keeps_everything_else() {
        let short = ModelConfig {
            context: 8,
            ..ModelConfig::tiny()
        };
        let long = ModelConfig {
            context: 20,
            ..ModelConfig::tiny()
        };
        let vm_short = VarMap::new();
        PolicyNet::new(
            &short,
            seeded_var_builder(&vm_short, 1, DType::F32, &Device::Cpu),
        )
        .unwrap();
        let path = std::env::temp_dir().join(format!("qloop-resize-{}.st", std::process::id()));
        vm_short.save(&path).unwrap();
        let vm_long = VarMap::new();
        PolicyNet::new(
            &long,
            seeded_var_builder(&vm_long, 2, DType::F32, &Device::Cpu),
        )
        .unwrap();
        let resized = load_resizing_positions(&vm_long, &path).unwrap();
        assert_eq!(resized, vec!["dec.pos.weight", "enc.pos.weight"]);
        let get = |vm: &VarMap, name: &str| -> Vec<Vec<f32>> {
            let t = vm.data().lock().unwrap()[name].as_tensor().clone();
            if t.rank() == 2 {
                t.to_vec2().unwrap()
            } else {
                vec![t.flatten_all().unwrap().to_vec1().unwrap()]
            }
        };
        // enc.pos has context + 1 rows: 9 stored, 21 needed.
        let (a, b) = (
            get(&vm_short, "enc.pos.weight"),
            get(&vm_long, "enc.pos.weight"),
        );
        assert_eq!((a.len(), b.len()), (9, 21));
        assert_eq!(&b[..9], &a[..]);
        assert!(b[9..].iter().all(|row| row == &a[8]));
        let name = "enc.layers.0.attn.q.weight";
        assert_eq!(get(&vm_short, name), get(&vm_long, name));
        // Any other shape mismatch is an error naming the weight.
        let wide = ModelConfig {
            d_model: 32,
            ..long
        };
        let vm_wide = VarMap::new();
        PolicyNet::new(
            &wide,
            seeded_var_builder(&vm_wide, 2, DType::F32, &Device::Cpu),
        )
        .unwrap();
        let err = load_resizing_positions(&vm_wide, &path).unwrap_err();
        std::fs::remove_file(&path).unwrap();
        assert!(err.to_string().contains("weight"), "{err}");
    }

    #[test]
    fn the_same_seed_gives_the_same_weights_and_another_seed_others() {
        let (a, b, c) = (weights(3), weights(3), weights(4));
        assert_eq!(a, b);
        assert_ne!(a, c);
        // Layer-norm weights are the constant 1; linear weights follow candle's default
        // Kaiming normal (ReLU gain: std sqrt(2 / fan_in) = 0.354 at d_model 16; 256 samples,
        // s.e. of the std about 4%).
        let ln = a.iter().find(|(k, _)| k.ends_with("ln1.weight")).unwrap();
        assert!(ln.1.iter().all(|&v| v == 1.0));
        let q = a
            .iter()
            .find(|(k, _)| k.ends_with("attn.q.weight"))
            .unwrap();
        let n = q.1.len() as f32;
        let mean = q.1.iter().sum::<f32>() / n;
        let sd = (q.1.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / n).sqrt();
        assert!(
            (sd - 0.3536).abs() < 0.06 && mean.abs() < 0.07,
            "mean {mean}, sd {sd}"
        );
    }
}
