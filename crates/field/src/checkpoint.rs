//! Field checkpoints in safetensors (docs/formats.md §Checkpoint): both tables, both decoders
//! (one tensor per weight and bias), optionally the Adam state, and the config and scene box as JSON
//! metadata so a checkpoint is self-describing.
//!
//! The tables are block-sparse (format v2): only the blocks of `BLOCK_ENTRIES` entries in which the table
//! or its Adam state holds a non-zero value are written, so a checkpoint grows with the area the samples
//! have reached, not with the box. Tensor names: `geometry.blocks`, `colour.blocks` (u32 [n], increasing
//! block indices), `geometry.table`, `colour.table` ([n, BLOCK_ENTRIES, F], zero past the table's end);
//! `sdf_decoder.{w1,b1,w2,b2,w3,b3}`, `colour_decoder.*` (weights [out, in]); with an optimiser
//! `adam.{geometry,colour}.{m,v}` ([n, BLOCK_ENTRIES, F]), `adam.{geometry,colour}.steps` (u32, [n,
//! BLOCK_ENTRIES]), `adam.{sdf_decoder,colour_decoder}.{m,v}` (flat). Metadata: `format`, `config`,
//! `scene_box`, `table_block_entries`, `adam.*.step`. Dense v1 files (`[entries, F]` tables, no block
//! lists) still load.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use s3slam_math::{Aabb, Vec3};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};

use crate::FieldError;
use crate::adam::FieldOptimizer;
use crate::config::{FieldConfig, HIDDEN};
use crate::field::Field;
use crate::grads::{BLOCK_ENTRIES, TableGrads, f32_nonzero, mark_nonzero_blocks};
use crate::mlp::Mlp;

const FORMAT: &str = "s3slam-field-v2";
/// The dense format written before block-sparse tables; still read.
const FORMAT_V1: &str = "s3slam-field-v1";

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

/// The values of `blocks` (each `BLOCK_ENTRIES` entries of `per_entry` values), zero past the end of `values`.
fn gather_blocks<T: Copy + Default>(values: &[T], per_entry: usize, blocks: &[u32]) -> Vec<T> {
    let block_len = BLOCK_ENTRIES * per_entry;
    let mut out = vec![T::default(); blocks.len() * block_len];
    for (dst, &b) in out.chunks_exact_mut(block_len).zip(blocks) {
        let first = b as usize * block_len;
        let src = &values[first..(first + block_len).min(values.len())];
        dst[..src.len()].copy_from_slice(src);
    }
    out
}

/// Named pieces of a decoder: (suffix, flat range, shape).
pub(crate) fn mlp_pieces(mlp: &Mlp) -> Vec<(&'static str, std::ops::Range<usize>, Vec<usize>)> {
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
    meta.insert("table_block_entries".to_string(), BLOCK_ENTRIES.to_string());
    let tables = [
        ("geometry", &field.geometry, optimizer.map(|o| &o.geo)),
        ("colour", &field.colour, optimizer.map(|o| &o.col)),
    ];
    for (name, enc, state) in tables {
        // A block is stored when the table or its Adam state holds a non-zero value there, so that a
        // resumed run sees the same moments and step counts.
        let mut marks = enc.nonzero_block_marks();
        if let Some(st) = state {
            mark_nonzero_blocks(&st.m, f_n, &mut marks, f32_nonzero);
            mark_nonzero_blocks(&st.v, f_n, &mut marks, f32_nonzero);
            mark_nonzero_blocks(&st.steps, 1, &mut marks, |s| s != 0);
        }
        let mut blocks: Vec<u32> = Vec::new();
        TableGrads::for_each_block(&marks, enc.layout.total_entries, |first, _| {
            blocks.push((first / BLOCK_ENTRIES) as u32)
        });
        let n = blocks.len();
        tensors.push((format!("{name}.blocks"), Dtype::U32, vec![n], u32_bytes(&blocks)));
        let block_shape = vec![n, BLOCK_ENTRIES, f_n];
        tensors.push((
            format!("{name}.table"),
            Dtype::F32,
            block_shape.clone(),
            f32_bytes(&gather_blocks(&enc.table, f_n, &blocks)),
        ));
        if let Some(st) = state {
            tensors.push((
                format!("adam.{name}.m"),
                Dtype::F32,
                block_shape.clone(),
                f32_bytes(&gather_blocks(&st.m, f_n, &blocks)),
            ));
            tensors.push((
                format!("adam.{name}.v"),
                Dtype::F32,
                block_shape,
                f32_bytes(&gather_blocks(&st.v, f_n, &blocks)),
            ));
            let steps = gather_blocks(&st.steps, 1, &blocks);
            tensors.push((format!("adam.{name}.steps"), Dtype::U32, vec![n, BLOCK_ENTRIES], u32_bytes(&steps)));
            meta.insert(format!("adam.{name}.step"), st.global_step.to_string());
        }
    }
    if let Some(opt) = optimizer {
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

    /// The stored block indices of table `name` (v2): strictly increasing, inside a table of `entries`.
    fn block_list(&self, name: &str, entries: usize) -> Result<Vec<u32>, FieldError> {
        let tensor = format!("{name}.blocks");
        let t = self.st.tensor(&tensor).map_err(|e| self.err(format!("tensor `{tensor}`: {e}")))?;
        let n = match t.shape() {
            [n] => *n,
            other => return Err(self.err(format!("tensor `{tensor}` has shape {other:?}, expected [n]"))),
        };
        let mut blocks = vec![0u32; n];
        self.u32s(&tensor, &[n], &mut blocks)?;
        let total = entries.div_ceil(BLOCK_ENTRIES);
        if let Some(i) = (0..n).find(|&i| blocks[i] as usize >= total || (i > 0 && blocks[i] <= blocks[i - 1])) {
            return Err(self.err(format!(
                "tensor `{tensor}`: block {} at position {i} is out of order or past the table's {total} blocks",
                blocks[i]
            )));
        }
        Ok(blocks)
    }

    /// Reads the block-sparse f32 tensor `name` ([n, BLOCK_ENTRIES, per_entry]) into the dense `out`, whose
    /// other blocks must already be zero.
    fn f32_blocks(&self, name: &str, blocks: &[u32], per_entry: usize, out: &mut [f32]) -> Result<(), FieldError> {
        let mut values = vec![0f32; blocks.len() * BLOCK_ENTRIES * per_entry];
        self.f32s(name, &[blocks.len(), BLOCK_ENTRIES, per_entry], &mut values)?;
        scatter_blocks(&values, per_entry, blocks, out);
        Ok(())
    }

    /// As `f32_blocks`, for a u32 tensor of one value per entry ([n, BLOCK_ENTRIES]).
    fn u32_blocks(&self, name: &str, blocks: &[u32], out: &mut [u32]) -> Result<(), FieldError> {
        let mut values = vec![0u32; blocks.len() * BLOCK_ENTRIES];
        self.u32s(name, &[blocks.len(), BLOCK_ENTRIES], &mut values)?;
        scatter_blocks(&values, 1, blocks, out);
        Ok(())
    }
}

/// Writes each block of `values` to its place in `out` (the inverse of `gather_blocks`; the padding past
/// the end of `out` is dropped).
fn scatter_blocks<T: Copy>(values: &[T], per_entry: usize, blocks: &[u32], out: &mut [T]) {
    let block_len = BLOCK_ENTRIES * per_entry;
    for (src, &b) in values.chunks_exact(block_len).zip(blocks) {
        let first = b as usize * block_len;
        let end = (first + block_len).min(out.len());
        out[first..end].copy_from_slice(&src[..end - first]);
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
    let sparse = match get("format")?.as_str() {
        FORMAT => true,
        FORMAT_V1 => false,
        other => return Err(ck_err(format!("format `{other}`, expected `{FORMAT}` or `{FORMAT_V1}`"))),
    };
    if sparse && get("table_block_entries")? != &BLOCK_ENTRIES.to_string() {
        let got = get("table_block_entries")?;
        return Err(ck_err(format!("metadata `table_block_entries` is {got}, this build reads {BLOCK_ENTRIES}")));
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
    // Per table, the stored blocks (v2) or None (dense v1).
    let mut block_lists: Vec<Option<Vec<u32>>> = Vec::new();
    for (name, enc) in [("geometry", &mut field.geometry), ("colour", &mut field.colour)] {
        if sparse {
            let blocks = rd.block_list(name, enc.layout.total_entries)?;
            enc.table.fill(0.0);
            rd.f32_blocks(&format!("{name}.table"), &blocks, f_n, &mut enc.table)?;
            block_lists.push(Some(blocks));
        } else {
            rd.f32s(&format!("{name}.table"), &[enc.layout.total_entries, f_n], &mut enc.table)?;
            block_lists.push(None);
        }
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
        for ((name, st), blocks) in [("geometry", &mut opt.geo), ("colour", &mut opt.col)].into_iter().zip(&block_lists)
        {
            let entries = st.steps.len();
            if let Some(blocks) = blocks {
                // A fresh optimiser's moments and step counts are zero everywhere.
                rd.f32_blocks(&format!("adam.{name}.m"), blocks, f_n, &mut st.m)?;
                rd.f32_blocks(&format!("adam.{name}.v"), blocks, f_n, &mut st.v)?;
                rd.u32_blocks(&format!("adam.{name}.steps"), blocks, &mut st.steps)?;
            } else {
                rd.f32s(&format!("adam.{name}.m"), &[entries, f_n], &mut st.m)?;
                rd.f32s(&format!("adam.{name}.v"), &[entries, f_n], &mut st.v)?;
                rd.u32s(&format!("adam.{name}.steps"), &[entries], &mut st.steps)?;
            }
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
