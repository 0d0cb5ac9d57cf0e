//! Field configuration (defaults = the paper's settings, docs/model.md §Encoding, §Optimisation) and the
//! tri-plane level layout derived from it and the scene box: tiny-cuda-nn resolutions, dense vs hashed
//! levels, table offsets (paper §3.1–3.2, eq. (1)–(2); docs/model.md §Encoding).

use serde::{Deserialize, Serialize};

use crate::FieldError;

/// Width of both decoders' hidden layers (paper §3.3; docs/model.md §Decoders). Fixed: the SIMD kernels are
/// blocked for it.
pub const HIDDEN: usize = 32;

/// Hyper-parameters of the neural field and its optimiser. Every default is the paper's value.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FieldConfig {
    /// Number of resolution levels L of each tri-plane encoding (output width L × 3 planes × F features).
    pub levels: usize,
    /// Features F stored per grid vertex of each plane.
    pub features_per_level: usize,
    /// log2 of the per-plane table length T. A level with N² ≤ 2^T vertices is stored densely, a finer one is
    /// hashed. Raise it (e.g. 20) for a dense tri-plane; each +1 doubles the table of every level that stays
    /// hashed.
    pub log2_table_size: u32,
    /// Vertices per side of the coarsest level, N_min.
    pub base_resolution: u32,
    /// Cell size of the finest level: N_max = box side / finest cell. Level resolutions grow geometrically
    /// from N_min to N_max.
    pub finest_cell_m: f64,
    /// Table features start uniform in ± this value (from the seeded generator). At 0, the default, they
    /// start at zero, so a block no sample reaches stays zero and checkpoints skip it (tiny-cuda-nn uses
    /// 1e-4).
    pub init_scale: f32,
    /// Adam learning rate of the SDF and colour MLPs.
    pub lr_decoder: f32,
    /// Adam learning rate of the two encodings' tables (lazy Adam: only touched entries step).
    pub lr_encoding: f32,
    /// Adam β₁ of all field parameters.
    pub beta1: f32,
    /// Adam β₂ of all field parameters.
    pub beta2: f32,
    /// Adam ε of the tables.
    pub eps_encoding: f32,
    /// Adam ε of the decoders, the tables' value by default (PyTorch's usual 1e-8 is an alternative).
    pub eps_decoder: f32,
}

impl Default for FieldConfig {
    fn default() -> Self {
        Self {
            levels: 16,
            features_per_level: 2,
            log2_table_size: 18,
            base_resolution: 16,
            finest_cell_m: 0.02,
            init_scale: 0.0,
            lr_decoder: 0.01,
            lr_encoding: 0.01,
            beta1: 0.9,
            beta2: 0.99,
            eps_encoding: 1e-15,
            eps_decoder: 1e-15,
        }
    }
}

impl FieldConfig {
    /// Checks every value's range; the error names the offending field.
    pub fn validate(&self) -> Result<(), FieldError> {
        let bad = |m: String| Err(FieldError::BadConfig(m));
        if !(1..=32).contains(&self.levels) {
            return bad(format!("levels = {} (must be 1..=32)", self.levels));
        }
        if !(1..=8).contains(&self.features_per_level) {
            return bad(format!("features_per_level = {} (must be 1..=8)", self.features_per_level));
        }
        if !(4..=26).contains(&self.log2_table_size) {
            return bad(format!("log2_table_size = {} (must be 4..=26)", self.log2_table_size));
        }
        // Every plane holds at most 2^T entries (a dense one has N² ≤ 2^T, a hashed one 2^T), so no
        // scene box can give a table larger than L·3·2^T; the bound is reached when every level is hashed.
        let most_entries = self.levels as u64 * 3 * (1u64 << self.log2_table_size);
        let (limit, index) = table_entry_limit(self.features_per_level);
        if most_entries > limit {
            return bad(format!(
                "levels = {l} and log2_table_size = {t} allow up to {l} x 3 planes x 2^{t} = {most_entries} \
                 table entries, more than the {limit} that {index} can address (lower levels or \
                 log2_table_size)",
                l = self.levels,
                t = self.log2_table_size
            ));
        }
        if !(2..=1 << 20).contains(&self.base_resolution) {
            return bad(format!("base_resolution = {} (must be >= 2)", self.base_resolution));
        }
        if !(self.finest_cell_m.is_finite() && self.finest_cell_m > 0.0) {
            return bad(format!("finest_cell_m = {} (must be > 0)", self.finest_cell_m));
        }
        if !(self.init_scale.is_finite() && self.init_scale >= 0.0) {
            return bad(format!("init_scale = {} (must be >= 0)", self.init_scale));
        }
        for (name, v) in [("lr_decoder", self.lr_decoder), ("lr_encoding", self.lr_encoding)] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(format!("{name} = {v} (must be >= 0)"));
            }
        }
        for (name, v) in [("beta1", self.beta1), ("beta2", self.beta2)] {
            if !(0.0..1.0).contains(&v) {
                return bad(format!("{name} = {v} (must be in [0, 1))"));
            }
        }
        for (name, v) in [("eps_encoding", self.eps_encoding), ("eps_decoder", self.eps_decoder)] {
            if !(v.is_finite() && v > 0.0) {
                return bad(format!("{name} = {v} (must be > 0)"));
            }
        }
        Ok(())
    }

    /// Length of one encoding's output, L·3·F (96 for the paper).
    pub fn encoding_dim(&self) -> usize {
        self.levels * 3 * self.features_per_level
    }
}

/// Most table entries of one encoding that the kernels of encoding.rs can index with `features` per
/// entry, and why. Corner entries are held as u32 (the cell batches of the table backward; the AVX-512
/// corner arithmetic wraps in i32 lanes but is stored as u32), so the largest entry, total − 1, must
/// be ≤ u32::MAX. With F = 2 the AVX-512 encoding also gathers one 8-byte entry per lane with
/// `_mm512_i32gather_epi64`, whose 32-bit lane index is sign-extended: the largest entry must be
/// ≤ i32::MAX.
fn table_entry_limit(features: usize) -> (u64, &'static str) {
    if features == 2 {
        (1 << 31, "the F = 2 AVX-512 gathers' i32 entry indices")
    } else {
        (1 << 32, "the kernels' u32 corner entries")
    }
}

/// One resolution level of a tri-plane encoding.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LevelInfo {
    /// Vertices per side N_l; the grid covers the normalised square [0, 1]² with N_l − 1 cells.
    pub resolution: u32,
    /// Whether the level is hashed (N_l² > 2^T) rather than stored dense.
    pub hashed: bool,
    /// Table entries per plane: N_l² when dense, 2^T when hashed.
    pub entries_per_plane: usize,
    /// Entry index of this level's xy plane; xz and yz follow at `+entries_per_plane`, `+2·`.
    pub offset: usize,
}

/// Level resolutions and table offsets of one tri-plane encoding over one scene box.
#[derive(Clone, Debug, PartialEq)]
pub struct EncodingLayout {
    /// Levels, coarse to fine.
    pub levels: Vec<LevelInfo>,
    /// Features per entry F.
    pub features: usize,
    /// Total table entries over all levels and planes (parameters = entries · F).
    pub total_entries: usize,
    /// 2^T − 1.
    pub hash_mask: u32,
}

/// Second factor of the S3-SLAM spatial hash (paper eq. 1; the first is 1).
pub const HASH_PRIME: u32 = 2_654_435_761;

impl EncodingLayout {
    /// The layout for `cfg` over a box whose largest side is `side_m` metres.
    ///
    /// `N_l = ceil(N_min·b^l − 1) + 1` with `b = (N_max/N_min)^(1/(L−1))`, `N_max = side/cell`
    /// (tiny-cuda-nn). The ceiling is taken with a 1e-9 tolerance so that `N_min·b^(L−1) − 1`, which is
    /// `N_max − 1` up to rounding, does not jump to the next integer.
    pub fn new(cfg: &FieldConfig, side_m: f64) -> Result<Self, FieldError> {
        cfg.validate()?;
        if !(side_m.is_finite() && side_m > 0.0) {
            return Err(FieldError::BadSceneBox(format!("largest side {side_m} m")));
        }
        let n_min = cfg.base_resolution as f64;
        let n_max = side_m / cfg.finest_cell_m;
        if n_max < n_min {
            return Err(FieldError::BadConfig(format!(
                "finest resolution {n_max:.2} (box side {side_m} m / finest_cell_m {}) is below \
                 base_resolution {}",
                cfg.finest_cell_m, cfg.base_resolution
            )));
        }
        if n_max > (1u64 << 24) as f64 {
            return Err(FieldError::BadConfig(format!("finest resolution {n_max:.0} exceeds 2^24")));
        }
        let b = if cfg.levels > 1 { (n_max / n_min).powf(1.0 / (cfg.levels - 1) as f64) } else { 1.0 };
        let table = 1usize << cfg.log2_table_size;
        let mut levels = Vec::with_capacity(cfg.levels);
        let mut offset = 0usize;
        for l in 0..cfg.levels {
            let scale = n_min * b.powi(l as i32) - 1.0;
            let resolution = ((scale - 1e-9).ceil() as u32 + 1).max(2);
            let dense = (resolution as usize) * (resolution as usize);
            let hashed = dense > table;
            let entries_per_plane = if hashed { table } else { dense };
            levels.push(LevelInfo { resolution, hashed, entries_per_plane, offset });
            offset += 3 * entries_per_plane;
        }
        Ok(Self { levels, features: cfg.features_per_level, total_entries: offset, hash_mask: (table - 1) as u32 })
    }

    /// Table entry of vertex (u, v) of plane `plane` (0 = xy, 1 = xz, 2 = yz) at level `l`.
    #[inline(always)]
    pub fn entry(&self, l: usize, plane: usize, u: u32, v: u32) -> usize {
        let lv = &self.levels[l];
        let local = if lv.hashed { (u ^ v.wrapping_mul(HASH_PRIME)) & self.hash_mask } else { u + v * lv.resolution };
        lv.offset + plane * lv.entries_per_plane + local as usize
    }

    /// Level-plane `lp` (level `lp / 3`, plane `lp % 3`): its level, its projected axes and the table
    /// offset of its plane.
    #[inline(always)]
    pub fn level_plane(&self, lp: usize) -> (&LevelInfo, (usize, usize), usize) {
        let lv = &self.levels[lp / 3];
        (lv, PLANE_AXES[lp % 3], lv.offset + (lp % 3) * lv.entries_per_plane)
    }

    /// Number of table parameters (entries · F).
    pub fn param_count(&self) -> usize {
        self.total_entries * self.features
    }
}

/// Projected axes (u, v) of the three planes, in output order [xy, xz, yz] (paper §3.1–3.2, eq. (1)–(2);
/// docs/model.md §Encoding).
pub const PLANE_AXES: [(usize, usize); 3] = [(0, 1), (0, 2), (1, 2)];

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn defaults_round_trip_and_reject_unknown() {
        let cfg = FieldConfig::default();
        cfg.validate().unwrap();
        let json = serde_json::to_string(&cfg).unwrap();
        let back: FieldConfig = serde_json::from_str(&json).unwrap();
        assert_eq!(back, cfg);
        let partial: FieldConfig = serde_json::from_str(r#"{"levels": 8}"#).unwrap();
        assert_eq!(partial.levels, 8);
        assert_eq!(partial.finest_cell_m, 0.02);
        assert!(serde_json::from_str::<FieldConfig>(r#"{"levelz": 8}"#).is_err());
        let bad = FieldConfig { beta2: 1.0, ..FieldConfig::default() };
        assert!(matches!(bad.validate(), Err(FieldError::BadConfig(m)) if m.contains("beta2")));
    }

    /// The table-size bound of `validate`: L·3·2^T entries must fit the kernels' entry indices
    /// (2^31 with F = 2, 2^32 otherwise). Just under passes, just over is refused with the numbers.
    /// (The built-in presets set no `[field]` key, so they validate as the default; the slam crate's
    /// preset test loads each of them through this check.)
    #[test]
    fn validate_refuses_tables_the_kernels_cannot_index() {
        let with = |levels, log2_table_size, features_per_level| FieldConfig {
            levels,
            log2_table_size,
            features_per_level,
            ..FieldConfig::default()
        };
        FieldConfig::default().validate().unwrap();
        // 21 · 3 · 2^25 = 2_113_929_216 ≤ 2^31; 22 · 3 · 2^25 = 2_214_592_512 > 2^31.
        with(21, 25, 2).validate().unwrap();
        with(10, 26, 2).validate().unwrap();
        with(32, 24, 2).validate().unwrap();
        for (levels, t, entries) in [(22, 25, "2214592512"), (11, 26, "2214592512")] {
            let err = with(levels, t, 2).validate().unwrap_err().to_string();
            assert!(err.contains(entries) && err.contains("2147483648") && err.contains("i32"), "{err}");
        }
        // Other F: only the u32 entries bind. 21 · 3 · 2^26 = 4_227_858_432 ≤ 2^32 < 22 · 3 · 2^26.
        with(21, 26, 1).validate().unwrap();
        with(21, 26, 4).validate().unwrap();
        let err = with(22, 26, 1).validate().unwrap_err().to_string();
        assert!(err.contains("4429185024") && err.contains("4294967296"), "{err}");
        // The bound is reached: with every level hashed (N_min² > 2^T) a layout just under the limit
        // has L·3·2^T entries and its largest entry index is still a valid i32 (no table is allocated).
        let all_hashed = FieldConfig { base_resolution: 5793, finest_cell_m: 1.0 / 6000.0, ..with(21, 25, 2) };
        let layout = EncodingLayout::new(&all_hashed, 1.0).unwrap();
        assert!(layout.levels.iter().all(|l| l.hashed));
        assert_eq!(layout.total_entries, (21 * 3) << 25);
        assert!(i32::try_from(layout.total_entries - 1).is_ok());
        let over = FieldConfig { levels: 22, ..all_hashed };
        assert!(matches!(EncodingLayout::new(&over, 1.0), Err(FieldError::BadConfig(_))));
    }
}
