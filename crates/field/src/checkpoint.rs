//! Field checkpoints in safetensors (docs/formats.md §Checkpoint): both tables, both decoders
//! (one tensor per weight and bias), optionally the Adam state, and the config and scene box as JSON
//! metadata so a checkpoint is self-describing.
//!
//! Tensor names: `geometry.table`, `colour.table` ([entries, F]); `sdf_decoder.{w1,b1,w2,b2,w3,b3}`,
//! `colour_decoder.*` (weights [out, in]); with an optimiser `adam.{geometry,colour}.{m,v}` ([entries,
//! F]), `adam.{geometry,colour}.steps` (u32, [entries]), `adam.{sdf_decoder,colour_decoder}.{m,v}`
//! (flat). Metadata: `format`, `config`, `scene_box`, `adam.*.step`.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use s3slam_math::{Aabb, Vec3};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};

use crate::FieldError;
use crate::adam::FieldOptimizer;
use crate::config::{FieldConfig, HIDDEN};
use crate::field::Field;
use crate::mlp::Mlp;

const FORMAT: &str = "s3slam-field-v1";

/// A loaded checkpoint.
#[derive(Clone, Debug)]
pub struct Checkpoint {
    /// The field.
    pub field: Field,
    /// The optimiser state, if it was saved.
    pub optimizer: Option<FieldOptimizer>,
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn u32_bytes(v: &[u32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// Named pieces of a decoder: (suffix, flat range, shape).
fn mlp_pieces(mlp: &Mlp) -> Vec<(&'static str, std::ops::Range<usize>, Vec<usize>)> {
    let o = mlp.offsets();
    vec![
        ("w1", o.w1..o.b1, vec![HIDDEN, mlp.input]),
        ("b1", o.b1..o.w2, vec![HIDDEN]),
        ("w2", o.w2..o.b2, vec![HIDDEN, HIDDEN]),
        ("b2", o.b2..o.w3, vec![HIDDEN]),
        ("w3", o.w3..o.b3, vec![mlp.output, HIDDEN]),
        ("b3", o.b3..o.total, vec![mlp.output]),
    ]
}

/// Writes `field` (and `optimizer`, if given) to `path`.
pub fn save_checkpoint(path: &Path, field: &Field, optimizer: Option<&FieldOptimizer>) -> Result<(), FieldError> {
    let ck_err = |problem: String| FieldError::Checkpoint { path: path.to_path_buf(), problem };
    if let Some(opt) = optimizer {
        opt.check_shape(field)?;
    }
    let f_n = field.cfg.features_per_level;
    // (name, dtype, shape, bytes)
    let mut tensors: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
    for (name, enc) in [("geometry", &field.geometry), ("colour", &field.colour)] {
        tensors.push((format!("{name}.table"), Dtype::F32, vec![enc.layout.total_entries, f_n], f32_bytes(&enc.table)));
    }
    for (name, mlp) in [("sdf_decoder", &field.sdf_mlp), ("colour_decoder", &field.colour_mlp)] {
        for (piece, range, shape) in mlp_pieces(mlp) {
            tensors.push((format!("{name}.{piece}"), Dtype::F32, shape, f32_bytes(&mlp.params[range])));
        }
    }
    let mut meta = HashMap::new();
    meta.insert("format".to_string(), FORMAT.to_string());
    let cfg_json = serde_json::to_string(&field.cfg).map_err(|e| ck_err(format!("config to JSON: {e}")))?;
    meta.insert("config".to_string(), cfg_json);
    let b = &field.scene_box;
    meta.insert("scene_box".to_string(), format!("{:?}", [b.min[0], b.min[1], b.min[2], b.max[0], b.max[1], b.max[2]]));
    if let Some(opt) = optimizer {
        for (name, st) in [("geometry", &opt.geo), ("colour", &opt.col)] {
            let entries = st.steps.len();
            tensors.push((format!("adam.{name}.m"), Dtype::F32, vec![entries, f_n], f32_bytes(&st.m)));
            tensors.push((format!("adam.{name}.v"), Dtype::F32, vec![entries, f_n], f32_bytes(&st.v)));
            tensors.push((format!("adam.{name}.steps"), Dtype::U32, vec![entries], u32_bytes(&st.steps)));
            meta.insert(format!("adam.{name}.step"), st.global_step.to_string());
        }
        for (name, st) in [("sdf_decoder", &opt.sdf), ("colour_decoder", &opt.colour)] {
            tensors.push((format!("adam.{name}.m"), Dtype::F32, vec![st.m.len()], f32_bytes(&st.m)));
            tensors.push((format!("adam.{name}.v"), Dtype::F32, vec![st.v.len()], f32_bytes(&st.v)));
            meta.insert(format!("adam.{name}.step"), st.step.to_string());
        }
    }
    let views = tensors
        .iter()
        .map(|(n, dt, shape, bytes)| TensorView::new(*dt, shape.clone(), bytes).map(|v| (n.clone(), v)))
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| ck_err(format!("building tensors: {e}")))?;
    let bytes = serialize_sorted(views, Some(meta)).map_err(|e| ck_err(format!("serialising: {e}")))?;
    std::fs::write(path, bytes).map_err(|source| FieldError::Io { path: path.to_path_buf(), source })
}

/// `safetensors::serialize`, with the JSON header's keys in sorted order at every level. The crate
/// writes the metadata from a `HashMap`, whose order changes from process to process, so two runs
/// that are otherwise bit-identical would write different files.
pub fn serialize_sorted<S, V, I>(data: I, metadata: Option<HashMap<String, String>>) -> Result<Vec<u8>, String>
where
    S: AsRef<str> + Ord + std::fmt::Display,
    V: safetensors::View,
    I: IntoIterator<Item = (S, V)>,
{
    let mut bytes = safetensors::serialize(data, metadata).map_err(|e| e.to_string())?;
    let header_len = bytes
        .get(..8)
        .and_then(|b| <[u8; 8]>::try_from(b).ok())
        .map(u64::from_le_bytes)
        .and_then(|n| usize::try_from(n).ok())
        .filter(|&n| bytes.len() >= 8 + n)
        .ok_or("safetensors wrote no header")?;
    let header = &bytes[8..8 + header_len];
    let value: serde_json::Value = serde_json::from_slice(header).map_err(|e| format!("header: {e}"))?;
    let mut sorted = String::with_capacity(header_len);
    write_sorted_json(&value, &mut sorted);
    // Same content, compact either way: the length is the same; the crate pads with spaces.
    if sorted.len() > header_len {
        return Err(format!("sorted header is {} bytes, the original {header_len}", sorted.len()));
    }
    let padded = format!("{sorted:<header_len$}");
    bytes[8..8 + header_len].copy_from_slice(padded.as_bytes());
    Ok(bytes)
}

/// Compact JSON with object keys sorted.
fn write_sorted_json(value: &serde_json::Value, out: &mut String) {
    match value {
        serde_json::Value::Object(map) => {
            let mut entries: Vec<_> = map.iter().collect();
            entries.sort_by(|a, b| a.0.cmp(b.0));
            out.push('{');
            for (i, (k, v)) in entries.into_iter().enumerate() {
                if i > 0 {
                    out.push(',');
                }
                out.push_str(&serde_json::Value::String(k.clone()).to_string());
                out.push(':');
                write_sorted_json(v, out);
            }
            out.push('}');
        }
        serde_json::Value::Array(items) => {
            out.push('[');
            for (i, v) in items.iter().enumerate() {
                if i > 0 {
                    out.push(',');
                }
                write_sorted_json(v, out);
            }
            out.push(']');
        }
        other => out.push_str(&other.to_string()),
    }
}

struct Reader<'a> {
    path: PathBuf,
    st: SafeTensors<'a>,
}

impl Reader<'_> {
    fn err(&self, problem: String) -> FieldError {
        FieldError::Checkpoint { path: self.path.clone(), problem }
    }

    fn raw(&self, name: &str, dtype: Dtype, shape: &[usize]) -> Result<&[u8], FieldError> {
        let t = self.st.tensor(name).map_err(|e| self.err(format!("tensor `{name}`: {e}")))?;
        if t.dtype() != dtype || t.shape() != shape {
            return Err(self.err(format!(
                "tensor `{name}` is {:?} {:?}, expected {dtype:?} {shape:?} for this config",
                t.dtype(),
                t.shape()
            )));
        }
        Ok(t.data())
    }

    fn f32s(&self, name: &str, shape: &[usize], out: &mut [f32]) -> Result<(), FieldError> {
        let data = self.raw(name, Dtype::F32, shape)?;
        for (o, c) in out.iter_mut().zip(data.chunks_exact(4)) {
            *o = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
        }
        if let Some(bad) = out.iter().position(|v| !v.is_finite()) {
            return Err(self.err(format!("tensor `{name}` holds a non-finite value at {bad}")));
        }
        Ok(())
    }

    fn u32s(&self, name: &str, shape: &[usize], out: &mut [u32]) -> Result<(), FieldError> {
        let data = self.raw(name, Dtype::U32, shape)?;
        for (o, c) in out.iter_mut().zip(data.chunks_exact(4)) {
            *o = u32::from_le_bytes([c[0], c[1], c[2], c[3]]);
        }
        Ok(())
    }
}

/// Reads a checkpoint. With `expected`, refuses one whose config differs, naming the differing keys.
pub fn load_checkpoint(path: &Path, expected: Option<&FieldConfig>) -> Result<Checkpoint, FieldError> {
    let ck_err = |problem: String| FieldError::Checkpoint { path: path.to_path_buf(), problem };
    let bytes = std::fs::read(path).map_err(|source| FieldError::Io { path: path.to_path_buf(), source })?;
    let (_, header) = SafeTensors::read_metadata(&bytes)
        .map_err(|e| ck_err(format!("not a readable safetensors file (truncated or corrupt?): {e}")))?;
    let st = SafeTensors::deserialize(&bytes)
        .map_err(|e| ck_err(format!("not a readable safetensors file (truncated or corrupt?): {e}")))?;
    let meta = header.metadata().clone().unwrap_or_default();
    let get = |k: &str| meta.get(k).ok_or_else(|| ck_err(format!("metadata `{k}` missing")));
    if get("format")? != FORMAT {
        return Err(ck_err(format!("format `{}`, expected `{FORMAT}`", get("format")?)));
    }
    let cfg: FieldConfig =
        serde_json::from_str(get("config")?).map_err(|e| ck_err(format!("metadata `config`: {e}")))?;
    if let Some(exp) = expected
        && exp != &cfg
    {
        let (a, b) = (serde_json::to_value(&cfg), serde_json::to_value(exp));
        let diff: Vec<String> = match (a, b) {
            (Ok(serde_json::Value::Object(a)), Ok(serde_json::Value::Object(b))) => a
                .iter()
                .filter(|(k, v)| b.get(*k) != Some(*v))
                .map(|(k, v)| {
                    format!("{k}: checkpoint {v}, expected {}", b.get(k).map_or("-".into(), |x| x.to_string()))
                })
                .collect(),
            _ => vec!["(unprintable)".into()],
        };
        return Err(ck_err(format!("config differs from the expected one: {}", diff.join("; "))));
    }
    let bx: Vec<f64> =
        serde_json::from_str(get("scene_box")?).map_err(|e| ck_err(format!("metadata `scene_box`: {e}")))?;
    if bx.len() != 6 {
        return Err(ck_err(format!("metadata `scene_box` has {} numbers, expected 6", bx.len())));
    }
    let scene_box = Aabb::new(Vec3::new(bx[0], bx[1], bx[2]), Vec3::new(bx[3], bx[4], bx[5]));
    let mut field = Field::new(cfg, scene_box, 0).map_err(|e| ck_err(format!("config or box: {e}")))?;
    let rd = Reader { path: path.to_path_buf(), st };
    let f_n = field.cfg.features_per_level;
    for (name, enc) in [("geometry", &mut field.geometry), ("colour", &mut field.colour)] {
        let shape = [enc.layout.total_entries, f_n];
        rd.f32s(&format!("{name}.table"), &shape, &mut enc.table)?;
    }
    for (name, mlp) in [("sdf_decoder", &mut field.sdf_mlp), ("colour_decoder", &mut field.colour_mlp)] {
        for (piece, range, shape) in mlp_pieces(mlp) {
            rd.f32s(&format!("{name}.{piece}"), &shape, &mut mlp.params[range])?;
        }
    }
    let optimizer = if meta.contains_key("adam.sdf_decoder.step") {
        let mut opt = FieldOptimizer::new(&field);
        let step = |k: &str| -> Result<u32, FieldError> {
            get(k)?.parse().map_err(|e| ck_err(format!("metadata `{k}`: {e}")))
        };
        for (name, st) in [("geometry", &mut opt.geo), ("colour", &mut opt.col)] {
            let entries = st.steps.len();
            rd.f32s(&format!("adam.{name}.m"), &[entries, f_n], &mut st.m)?;
            rd.f32s(&format!("adam.{name}.v"), &[entries, f_n], &mut st.v)?;
            rd.u32s(&format!("adam.{name}.steps"), &[entries], &mut st.steps)?;
            st.global_step = step(&format!("adam.{name}.step"))?;
        }
        for (name, st) in [("sdf_decoder", &mut opt.sdf), ("colour_decoder", &mut opt.colour)] {
            let n = st.m.len();
            rd.f32s(&format!("adam.{name}.m"), &[n], &mut st.m)?;
            rd.f32s(&format!("adam.{name}.v"), &[n], &mut st.v)?;
            st.step = step(&format!("adam.{name}.step"))?;
        }
        Some(opt)
    } else {
        None
    };
    Ok(Checkpoint { field, optimizer })
}
