//! The neural field of S3-SLAM (paper §3, docs/model.md §Scene box, §Encoding, §Decoders): two sparse
//! tri-plane encodings (geometry, colour) and two decoders, with the fused chunk forward/backward the
//! renderer calls.
//!
//! A call processes a chunk of world points in tiles of [`TILE`] samples: normalise → level-major
//! table lookups → decoder GEMMs, keeping every activation the backward needs in a reusable
//! [`FieldScratch`]. The backward then returns point gradients (tracking) and/or accumulates
//! parameter gradients into a sparse [`FieldGrads`] (mapping).

use rayon::prelude::*;
use s3slam_math::{Aabb, Rng};

use crate::FieldError;
use crate::config::{FieldConfig, HIDDEN, PLANE_AXES};
use crate::encoding::{TriPlaneEncoding, backward_tile_tables_pair};
use crate::grads::{FieldGrads, GradShape};
use crate::mlp::{Mlp, OutputActivation};
use crate::simd::{Isa, TILE};

/// Which gradients the backward of a forward pass will be asked for; the forward stores only what
/// those need (tracking keeps the encodings' spatial derivatives, mapping needs neither extra).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct BackwardNeeds {
    /// Gradients of the parameters (mapping).
    pub params: bool,
    /// Gradients of the input points (tracking, pose refinement in mapping).
    pub points: bool,
}

impl BackwardNeeds {
    /// Inference only.
    pub const NONE: Self = Self { params: false, points: false };
    /// Tracking: point gradients only; all parameter-gradient work is skipped.
    pub const POINTS: Self = Self { params: false, points: true };
    /// Mapping with fixed poses: parameter gradients only.
    pub const PARAMS: Self = Self { params: true, points: false };
    /// Mapping with pose refinement (HBA): both.
    pub const ALL: Self = Self { params: true, points: true };
}

/// Reusable per-thread buffers of one chunk's forward (and backward). Grows to the largest chunk seen;
/// no allocation per call after warm-up. Keep chunks at a few hundred samples (e.g. 4–8 rays of 64) so
/// the activations stay in L2.
#[derive(Clone, Debug, Default)]
pub struct FieldScratch {
    n: usize,
    n_tiles: usize,
    needs: BackwardNeeds,
    colour: ColourPass,
    /// With [`ColourPass::Subset`]: the colour buffers hold only the kept samples, compacted into
    /// `n_col_tiles` tiles; `col_idx` maps each slot to its sample (`u32::MAX` for padding).
    n_col_tiles: usize,
    col_idx: Vec<u32>,
    col_pts: Vec<f32>,
    col_active: Vec<bool>,
    /// Field config and box the chunk was run with: guards against backward on another field.
    field_id: u64,
    pts: Vec<f32>,
    active: Vec<bool>,
    geo_feat: Vec<f32>,
    col_feat: Vec<f32>,
    geo_dfeat: Vec<f32>,
    col_dfeat: Vec<f32>,
    sdf_h1: Vec<f32>,
    sdf_h2: Vec<f32>,
    col_h1: Vec<f32>,
    col_h2: Vec<f32>,
    sdf_out: Vec<f32>,
    col_out: Vec<f32>,
    d_sdf_out: Vec<f32>,
    d_col_out: Vec<f32>,
    d_sdf_h1: Vec<f32>,
    d_sdf_h2: Vec<f32>,
    d_col_h1: Vec<f32>,
    d_col_h2: Vec<f32>,
    d_feat: Vec<f32>,
    d_norm: Vec<f32>,
    wt_sdf: Vec<f32>,
    wt_col: Vec<f32>,
    sdf: Vec<f32>,
    rgb: Vec<[f32; 3]>,
    inside: Vec<bool>,
}

/// What the last forward on a scratch did with the colour, which decides what may follow it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
enum ColourPass {
    /// [`Field::forward`]: every sample's colour.
    #[default]
    All,
    /// [`Field::forward_sdf`]: no colour and no backward.
    None,
    /// [`Field::forward_geometry`] ran; [`Field::forward_colour`] must come next.
    Pending,
    /// [`Field::forward_colour`] ran: the colour of the kept samples only.
    Subset,
}

fn grow(v: &mut Vec<f32>, n: usize) {
    if v.len() < n {
        v.resize(n, 0.0);
    }
}

impl FieldScratch {
    /// Empty buffers.
    pub fn new() -> Self {
        Self::default()
    }

    /// Samples of the last forward.
    pub fn len(&self) -> usize {
        self.n
    }

    /// Whether the last forward had no samples.
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// SDF of each sample, in units of the truncation (metric SDF = sdf · tr, docs/model.md §Decoders).
    pub fn sdf(&self) -> &[f32] {
        &self.sdf[..self.n]
    }

    /// Colour of each sample in [0, 1] (empty after [`Field::forward_sdf`] and between
    /// [`Field::forward_geometry`] and [`Field::forward_colour`]; zero where that pass kept no colour).
    pub fn rgb(&self) -> &[[f32; 3]] {
        match self.colour {
            ColourPass::All | ColourPass::Subset => &self.rgb[..self.n],
            ColourPass::None | ColourPass::Pending => &[],
        }
    }

    /// Whether each sample was a finite point inside the scene box. Samples outside have zero
    /// features (their outputs are the decoders' constants) and receive no gradient: exclude them
    /// from the losses.
    pub fn inside(&self) -> &[bool] {
        &self.inside[..self.n]
    }

    fn prepare(&mut self, n: usize, d: usize, needs: BackwardNeeds, geometry_only: bool, field_id: u64) {
        let t = n.div_ceil(TILE);
        self.n = n;
        self.n_tiles = t;
        self.needs = needs;
        self.colour = if geometry_only { ColourPass::None } else { ColourPass::All };
        self.field_id = field_id;
        let s = t * TILE;
        grow(&mut self.pts, 3 * s);
        if self.active.len() < s {
            self.active.resize(s, false);
        }
        grow(&mut self.geo_feat, d * s);
        grow(&mut self.sdf_h1, HIDDEN * s);
        grow(&mut self.sdf_h2, HIDDEN * s);
        grow(&mut self.sdf_out, s);
        if !geometry_only {
            self.grow_colour(d, s);
        }
        if needs.points {
            grow(&mut self.geo_dfeat, 2 * d * s);
        }
        if self.sdf.len() < n {
            self.sdf.resize(n, 0.0);
            self.rgb.resize(n, [0.0; 3]);
            self.inside.resize(n, false);
        }
    }

    /// Colour buffers for `s` sample slots (all samples, or the compacted kept ones).
    fn grow_colour(&mut self, d: usize, s: usize) {
        grow(&mut self.col_pts, 3 * s);
        if self.col_active.len() < s {
            self.col_active.resize(s, false);
        }
        grow(&mut self.col_feat, d * s);
        grow(&mut self.col_h1, HIDDEN * s);
        grow(&mut self.col_h2, HIDDEN * s);
        grow(&mut self.col_out, 3 * s);
        if self.needs.points {
            grow(&mut self.col_dfeat, 2 * d * s);
        }
    }
}

/// The scene representation: two tri-plane encodings and two decoders over one scene box.
#[derive(Clone, Debug)]
pub struct Field {
    pub(crate) cfg: FieldConfig,
    pub(crate) scene_box: Aabb,
    origin: [f32; 3],
    inv_side: f32,
    /// Normalised extent of each axis (size / largest side); points beyond are outside.
    extent: [f32; 3],
    pub(crate) geometry: TriPlaneEncoding,
    pub(crate) colour: TriPlaneEncoding,
    pub(crate) sdf_mlp: Mlp,
    pub(crate) colour_mlp: Mlp,
    isa: Isa,
    id: u64,
}

/// A sample evaluated by the f64 reference path.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RefSample {
    /// SDF in units of the truncation.
    pub sdf: f64,
    /// Colour in [0, 1].
    pub rgb: [f64; 3],
    /// Finite and inside the scene box.
    pub inside: bool,
}

/// Dense f64 parameter gradients of the reference path (small configurations only).
#[derive(Clone, Debug)]
pub struct RefGrads {
    /// Geometry table, entries · F.
    pub geometry_table: Vec<f64>,
    /// Colour table.
    pub colour_table: Vec<f64>,
    /// SDF decoder (flat layout).
    pub sdf_decoder: Vec<f64>,
    /// Colour decoder.
    pub colour_decoder: Vec<f64>,
}

impl Field {
    /// A freshly initialised field over `scene_box` (features U(±init_scale), decoders PyTorch-style),
    /// all drawn from `seed` through independent [`Rng`] forks.
    pub fn new(cfg: FieldConfig, scene_box: Aabb, seed: u64) -> Result<Self, FieldError> {
        cfg.validate()?;
        if !scene_box.is_valid() || scene_box.largest_side() <= 0.0 {
            return Err(FieldError::BadSceneBox(format!(
                "min {:?}, max {:?} (must be finite with min <= max and a positive side)",
                scene_box.min.as_slice(),
                scene_box.max.as_slice()
            )));
        }
        let side = scene_box.largest_side();
        let rng = Rng::new(seed);
        let geometry = TriPlaneEncoding::new(&cfg, side, &mut rng.fork(1))?;
        let colour = TriPlaneEncoding::new(&cfg, side, &mut rng.fork(2))?;
        let d = cfg.encoding_dim();
        let sdf_mlp = Mlp::new(d, 1, OutputActivation::Identity, &mut rng.fork(3));
        let colour_mlp = Mlp::new(d, 3, OutputActivation::Sigmoid, &mut rng.fork(4));
        let size = scene_box.size();
        let mut field = Self {
            origin: [0, 1, 2].map(|i| scene_box.min[i] as f32),
            inv_side: (1.0 / side) as f32,
            extent: [0, 1, 2].map(|i| (size[i] / side) as f32),
            cfg,
            scene_box,
            geometry,
            colour,
            sdf_mlp,
            colour_mlp,
            isa: Isa::detect(),
            id: 0,
        };
        field.id = field.layout_id();
        Ok(field)
    }

    /// A hash of the config and box: scratch buffers remember it to catch cross-field backward calls.
    fn layout_id(&self) -> u64 {
        let text = format!("{:?}{:?}", self.cfg, self.scene_box);
        text.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x100_0000_01b3))
    }

    /// The configuration.
    pub fn config(&self) -> &FieldConfig {
        &self.cfg
    }

    /// The scene box.
    pub fn scene_box(&self) -> &Aabb {
        &self.scene_box
    }

    /// The geometry encoding.
    pub fn geometry(&self) -> &TriPlaneEncoding {
        &self.geometry
    }

    /// The colour encoding.
    pub fn colour(&self) -> &TriPlaneEncoding {
        &self.colour
    }

    /// The SDF decoder.
    pub fn sdf_decoder(&self) -> &Mlp {
        &self.sdf_mlp
    }

    /// The colour decoder.
    pub fn colour_decoder(&self) -> &Mlp {
        &self.colour_mlp
    }

    /// The instruction set the fast kernels use.
    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// Forces an instruction set (tests, benchmarks); refused if this CPU lacks it.
    pub fn set_isa(&mut self, isa: Isa) -> Result<(), FieldError> {
        if !Isa::available().contains(&isa) {
            return Err(FieldError::BadConfig(format!("instruction set {isa:?} is not available on this CPU")));
        }
        self.isa = isa;
        Ok(())
    }

    /// Parameters of both encodings' tables.
    pub fn encoding_param_count(&self) -> usize {
        self.geometry.table.len() + self.colour.table.len()
    }

    /// Parameters of both decoders.
    pub fn decoder_param_count(&self) -> usize {
        self.sdf_mlp.param_count() + self.colour_mlp.param_count()
    }

    /// All parameters (the paper's "Param. (MB)" column is this count in millions, docs/model.md §Encoding).
    pub fn param_count(&self) -> usize {
        self.encoding_param_count() + self.decoder_param_count()
    }

    /// Parameters a checkpoint stores: both decoders, and the table entries in blocks that hold a
    /// non-zero feature (docs/model.md §Encoding, "Stored parameters"). At most [`Field::param_count`];
    /// with the default zero-initialised tables it grows with the area the samples have reached.
    pub fn stored_param_count(&self) -> usize {
        let f_n = self.cfg.features_per_level;
        (self.geometry.stored_entries() + self.colour.stored_entries()) * f_n + self.decoder_param_count()
    }

    /// Moves both tables into memory whose all-zero pages are never touched (values bit for bit the
    /// same, no huge pages): for a field that is only queried from now on, such as a retired submap's,
    /// whose resident memory then follows what its samples reached. Training it afterwards works, but
    /// on 4 KiB pages.
    pub fn compact_tables(&mut self) {
        self.geometry.compact();
        self.colour.compact();
    }

    /// Bytes of all parameters (f32); optimiser state is not included.
    pub fn param_bytes(&self) -> usize {
        self.param_count() * std::mem::size_of::<f32>()
    }

    /// Normalised coordinates of a world point, or `None` if it is non-finite or outside the box.
    pub fn normalise(&self, p_world: [f64; 3]) -> Option<[f64; 3]> {
        let side = self.scene_box.largest_side();
        let x = [0, 1, 2].map(|i| (p_world[i] - self.scene_box.min[i]) / side);
        let ext = self.scene_box.size() / side;
        (0..3).all(|i| x[i] >= 0.0 && x[i] <= ext[i]).then_some(x)
    }

    /// Reference forward of one point in f64 (tests, diagnostics).
    pub fn forward_ref(&self, p_world: [f64; 3]) -> RefSample {
        let d = self.cfg.encoding_dim();
        let x = self.normalise(p_world);
        let mut gf = vec![0.0; d];
        let mut cf = vec![0.0; d];
        if let Some(x) = x {
            self.geometry.encode_ref(x, &mut gf, None);
            self.colour.encode_ref(x, &mut cf, None);
        }
        let sdf = self.sdf_mlp.forward_ref(&gf).2[0];
        let c = self.colour_mlp.forward_ref(&cf).2;
        RefSample { sdf, rgb: [c[0], c[1], c[2]], inside: x.is_some() }
    }

    /// The sizes of this field's gradient buffers.
    pub fn grad_shape(&self) -> GradShape {
        GradShape {
            geometry_entries: self.geometry.layout.total_entries,
            colour_entries: self.colour.layout.total_entries,
            features: self.cfg.features_per_level,
            sdf_decoder_params: self.sdf_mlp.param_count(),
            colour_decoder_params: self.colour_mlp.param_count(),
        }
    }

    /// Zero (f32) gradient accumulators shaped for this field.
    pub fn new_grads(&self) -> FieldGrads {
        FieldGrads::zeros(&self.grad_shape())
    }

    /// Zero reference gradients shaped for this field.
    pub fn ref_grads(&self) -> RefGrads {
        RefGrads {
            geometry_table: vec![0.0; self.geometry.table.len()],
            colour_table: vec![0.0; self.colour.table.len()],
            sdf_decoder: vec![0.0; self.sdf_mlp.param_count()],
            colour_decoder: vec![0.0; self.colour_mlp.param_count()],
        }
    }

    /// Reference backward of one point in f64: adds parameter gradients into `grads` and returns
    /// dL/dp_world. Points outside the box get no gradient at all.
    pub fn backward_ref(&self, p_world: [f64; 3], d_sdf: f64, d_rgb: [f64; 3], grads: &mut RefGrads) -> [f64; 3] {
        let Some(x) = self.normalise(p_world) else {
            return [0.0; 3];
        };
        let d = self.cfg.encoding_dim();
        let side = self.scene_box.largest_side();
        let mut d_point = [0.0; 3];
        let parts = [(&self.geometry, &self.sdf_mlp, vec![d_sdf]), (&self.colour, &self.colour_mlp, d_rgb.to_vec())];
        for (i, (enc, mlp, d_out)) in parts.into_iter().enumerate() {
            let mut feat = vec![0.0; d];
            let mut jac = vec![[0.0; 3]; d];
            enc.encode_ref(x, &mut feat, Some(&mut jac));
            let (table_grad, mlp_grad) = if i == 0 {
                (&mut grads.geometry_table, &mut grads.sdf_decoder)
            } else {
                (&mut grads.colour_table, &mut grads.colour_decoder)
            };
            let d_feat = mlp.backward_ref(&feat, &d_out, mlp_grad);
            enc.backward_table_ref(x, &d_feat, table_grad);
            for (g, j) in d_feat.iter().zip(&jac) {
                for a in 0..3 {
                    d_point[a] += g * j[a] / side;
                }
            }
        }
        d_point
    }

    /// Normalises the points of tile `t` into the scratch; returns whether any lane is inactive.
    #[inline(always)]
    fn load_tile(&self, points: &[[f32; 3]], t: usize, pts: &mut [f32], active: &mut [bool]) -> bool {
        let mut any_inactive = false;
        for s in 0..TILE {
            let i = t * TILE + s;
            let mut ok = false;
            let mut x = [0.0f32; 3];
            if let Some(p) = points.get(i) {
                x = [0, 1, 2].map(|a| (p[a] - self.origin[a]) * self.inv_side);
                // NaN fails every comparison, so non-finite points land here as outside.
                ok = (0..3).all(|a| x[a] >= 0.0 && x[a] <= self.extent[a]);
            }
            if !ok {
                x = [0.0; 3];
                any_inactive = true;
            }
            for a in 0..3 {
                pts[a * TILE + s] = x[a];
            }
            active[s] = ok;
        }
        any_inactive
    }

    /// Chunk forward of both encodings and decoders for `points_world`. Results: [`FieldScratch::sdf`],
    /// [`FieldScratch::rgb`], [`FieldScratch::inside`]. `needs` says what [`Field::backward`] will be
    /// asked for afterwards.
    pub fn forward(&self, points_world: &[[f32; 3]], scratch: &mut FieldScratch, needs: BackwardNeeds) {
        self.forward_impl(points_world, scratch, needs, false);
    }

    /// Geometry-only chunk forward (SDF and inside flags; no colour, no backward), for meshing.
    pub fn forward_sdf(&self, points_world: &[[f32; 3]], scratch: &mut FieldScratch) {
        self.forward_impl(points_world, scratch, BackwardNeeds::NONE, true);
    }

    /// First pass of a two-pass forward: the SDF and inside flags of every point, keeping what the
    /// backward for `needs` uses. The renderer then chooses which samples need a colour (those with a
    /// rendering weight worth the work) and calls [`Field::forward_colour`].
    pub fn forward_geometry(&self, points_world: &[[f32; 3]], scratch: &mut FieldScratch, needs: BackwardNeeds) {
        self.forward_impl(points_world, scratch, needs, true);
        scratch.colour = ColourPass::Pending;
    }

    /// Second pass after [`Field::forward_geometry`]: the colour of the samples with `keep[i]` (and
    /// inside the box), encoded and decoded in compacted tiles; every other sample gets colour 0, and
    /// [`Field::backward`] ignores its `d_rgb`. With every sample kept, the outputs and gradients are
    /// those of [`Field::forward`] up to the summation order of the point gradients.
    pub fn forward_colour(&self, scratch: &mut FieldScratch, keep: &[bool]) -> Result<(), FieldError> {
        if scratch.field_id != self.id {
            return Err(FieldError::Incompatible { what: "FieldScratch (forward ran on another field)" });
        }
        if scratch.colour != ColourPass::Pending {
            return Err(FieldError::OutOfOrder("forward_colour without a forward_geometry before it"));
        }
        if keep.len() != scratch.n {
            return Err(FieldError::LengthMismatch { what: "keep", expected: scratch.n, got: keep.len() });
        }
        match self.isa {
            // SAFETY: the ISA was detected at runtime (Isa::detect / set_isa check availability).
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => unsafe { self.forward_colour_avx512(scratch, keep) },
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => unsafe { self.forward_colour_avx2(scratch, keep) },
            _ => self.forward_colour_body(scratch, keep),
        }
        scratch.colour = ColourPass::Subset;
        Ok(())
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx2,fma")]
    unsafe fn forward_colour_avx512(&self, sc: &mut FieldScratch, keep: &[bool]) {
        self.forward_colour_body(sc, keep)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn forward_colour_avx2(&self, sc: &mut FieldScratch, keep: &[bool]) {
        self.forward_colour_body(sc, keep)
    }

    #[inline(always)]
    fn forward_colour_body(&self, sc: &mut FieldScratch, keep: &[bool]) {
        let n = sc.n;
        let d = self.cfg.encoding_dim();
        let (ds, hs) = (d * TILE, HIDDEN * TILE);
        sc.col_idx.clear();
        sc.col_idx.extend((0..n).filter(|&i| keep[i] && sc.active[i]).map(|i| i as u32));
        let n_col = sc.col_idx.len();
        let nct = n_col.div_ceil(TILE);
        sc.col_idx.resize(nct * TILE, u32::MAX);
        sc.n_col_tiles = nct;
        sc.grow_colour(d, nct * TILE);
        for ct in 0..nct {
            let idx = &sc.col_idx[ct * TILE..(ct + 1) * TILE];
            let pts = &mut sc.col_pts[ct * 3 * TILE..(ct + 1) * 3 * TILE];
            let active = &mut sc.col_active[ct * TILE..(ct + 1) * TILE];
            let mut any_padding = false;
            for (slot, &i) in idx.iter().enumerate() {
                let on = i != u32::MAX;
                any_padding |= !on;
                active[slot] = on;
                let (t, lane) = (i as usize / TILE, i as usize % TILE);
                for a in 0..3 {
                    pts[a * TILE + slot] = if on { sc.pts[t * 3 * TILE + a * TILE + lane] } else { 0.0 };
                }
            }
            let feat = &mut sc.col_feat[ct * ds..(ct + 1) * ds];
            let dfs = 2 * ct * ds..2 * (ct + 1) * ds;
            let dfeat = sc.needs.points.then(|| &mut sc.col_dfeat[dfs.clone()]);
            self.colour.encode_tile(self.isa, pts, feat, dfeat);
            if any_padding {
                zero_inactive(&mut sc.col_feat[ct * ds..(ct + 1) * ds], active);
                if sc.needs.points {
                    zero_inactive(&mut sc.col_dfeat[dfs], active);
                }
            }
            self.colour_mlp.forward_tile(
                self.isa,
                &sc.col_feat[ct * ds..],
                &mut sc.col_h1[ct * hs..(ct + 1) * hs],
                &mut sc.col_h2[ct * hs..(ct + 1) * hs],
                &mut sc.col_out[ct * 3 * TILE..(ct + 1) * 3 * TILE],
            );
        }
        sc.rgb[..n].fill([0.0; 3]);
        for (k, &i) in sc.col_idx[..n_col].iter().enumerate() {
            let (ct, slot) = (k / TILE, k % TILE);
            let c = &sc.col_out[ct * 3 * TILE..];
            sc.rgb[i as usize] = [c[slot], c[TILE + slot], c[2 * TILE + slot]];
        }
    }

    /// Runs the chunk forward compiled for the field's instruction set, so the per-sample glue
    /// (normalisation, masking, output copies, sigmoid) is vectorised for it, not for baseline SSE.
    fn forward_impl(&self, points: &[[f32; 3]], sc: &mut FieldScratch, needs: BackwardNeeds, geometry_only: bool) {
        match self.isa {
            // SAFETY: the ISA was detected at runtime (Isa::detect / set_isa check availability).
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => unsafe { self.forward_avx512(points, sc, needs, geometry_only) },
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => unsafe { self.forward_avx2(points, sc, needs, geometry_only) },
            _ => self.forward_body(points, sc, needs, geometry_only),
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx2,fma")]
    unsafe fn forward_avx512(
        &self,
        points: &[[f32; 3]],
        sc: &mut FieldScratch,
        needs: BackwardNeeds,
        geometry_only: bool,
    ) {
        self.forward_body(points, sc, needs, geometry_only)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn forward_avx2(
        &self,
        points: &[[f32; 3]],
        sc: &mut FieldScratch,
        needs: BackwardNeeds,
        geometry_only: bool,
    ) {
        self.forward_body(points, sc, needs, geometry_only)
    }

    #[inline(always)]
    fn forward_body(&self, points: &[[f32; 3]], sc: &mut FieldScratch, needs: BackwardNeeds, geometry_only: bool) {
        let d = self.cfg.encoding_dim();
        sc.prepare(points.len(), d, needs, geometry_only, self.id);
        let isa = self.isa;
        let (ds, hs) = (d * TILE, HIDDEN * TILE);
        for t in 0..sc.n_tiles {
            let pts = &mut sc.pts[t * 3 * TILE..(t + 1) * 3 * TILE];
            let active = &mut sc.active[t * TILE..(t + 1) * TILE];
            let any_inactive = self.load_tile(points, t, pts, active);
            let pts = &*pts;
            let geo_feat = &mut sc.geo_feat[t * ds..(t + 1) * ds];
            let dfs = 2 * t * ds..2 * (t + 1) * ds;
            if geometry_only {
                let geo_df = needs.points.then(|| &mut sc.geo_dfeat[dfs.clone()]);
                self.geometry.encode_tile(isa, pts, geo_feat, geo_df);
            } else {
                let col_feat = &mut sc.col_feat[t * ds..(t + 1) * ds];
                let dfeats = needs.points.then(|| [&mut sc.geo_dfeat[dfs.clone()], &mut sc.col_dfeat[dfs.clone()]]);
                TriPlaneEncoding::encode_tile_pair(
                    isa,
                    [&self.geometry, &self.colour],
                    pts,
                    [geo_feat, col_feat],
                    dfeats,
                );
            }
            if any_inactive {
                // Outside lanes were encoded at x = 0: zero their features and derivatives.
                zero_inactive(&mut sc.geo_feat[t * ds..(t + 1) * ds], active);
                if !geometry_only {
                    zero_inactive(&mut sc.col_feat[t * ds..(t + 1) * ds], active);
                }
                if needs.points {
                    zero_inactive(&mut sc.geo_dfeat[dfs.clone()], active);
                    if !geometry_only {
                        zero_inactive(&mut sc.col_dfeat[dfs.clone()], active);
                    }
                }
            }
            self.sdf_mlp.forward_tile(
                isa,
                &sc.geo_feat[t * ds..],
                &mut sc.sdf_h1[t * hs..(t + 1) * hs],
                &mut sc.sdf_h2[t * hs..(t + 1) * hs],
                &mut sc.sdf_out[t * TILE..(t + 1) * TILE],
            );
            if !geometry_only {
                self.colour_mlp.forward_tile(
                    isa,
                    &sc.col_feat[t * ds..],
                    &mut sc.col_h1[t * hs..(t + 1) * hs],
                    &mut sc.col_h2[t * hs..(t + 1) * hs],
                    &mut sc.col_out[t * 3 * TILE..(t + 1) * 3 * TILE],
                );
            }
            let n_here = TILE.min(sc.n - t * TILE);
            for s in 0..n_here {
                let i = t * TILE + s;
                sc.sdf[i] = sc.sdf_out[t * TILE + s];
                sc.inside[i] = active[s];
                if !geometry_only {
                    let c = &sc.col_out[t * 3 * TILE..];
                    sc.rgb[i] = [c[s], c[TILE + s], c[2 * TILE + s]];
                }
            }
        }
    }

    /// Chunk backward of the last [`Field::forward`] on `scratch`. `d_sdf`, `d_rgb` are dL/d(sdf) and
    /// dL/d(rgb) per sample (samples outside the box are ignored). With `param_grads`, adds the
    /// gradients of every parameter (tables sparsely); with `d_points`, writes dL/dp_world per sample
    /// (zero outside). Passing `None` for `param_grads` skips all parameter-gradient work.
    pub fn backward(
        &self,
        scratch: &mut FieldScratch,
        d_sdf: &[f32],
        d_rgb: &[[f32; 3]],
        param_grads: Option<&mut FieldGrads>,
        d_points: Option<&mut [[f32; 3]]>,
    ) -> Result<(), FieldError> {
        let sc = scratch;
        let n = sc.n;
        if sc.field_id != self.id {
            return Err(FieldError::Incompatible { what: "FieldScratch (forward ran on another field)" });
        }
        match sc.colour {
            ColourPass::None => return Err(FieldError::NotPrepared("any (forward_sdf has no backward):")),
            ColourPass::Pending => {
                return Err(FieldError::OutOfOrder("backward after forward_geometry without its forward_colour"));
            }
            ColourPass::All | ColourPass::Subset => {}
        }
        for (what, got) in [("d_sdf", d_sdf.len()), ("d_rgb", d_rgb.len())] {
            if got != n {
                return Err(FieldError::LengthMismatch { what, expected: n, got });
            }
        }
        if let Some(dp) = d_points.as_deref() {
            if dp.len() != n {
                return Err(FieldError::LengthMismatch { what: "d_points", expected: n, got: dp.len() });
            }
            if !sc.needs.points {
                return Err(FieldError::NotPrepared("point"));
            }
        }
        if let Some(g) = param_grads.as_deref() {
            if !sc.needs.params {
                return Err(FieldError::NotPrepared("parameter"));
            }
            g.check_shape(&self.grad_shape())?;
        }
        if param_grads.is_none() && d_points.is_none() {
            return Ok(());
        }
        match self.isa {
            // SAFETY: the ISA was detected at runtime (Isa::detect / set_isa check availability).
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => unsafe { self.backward_avx512(sc, d_sdf, d_rgb, param_grads, d_points) },
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => unsafe { self.backward_avx2(sc, d_sdf, d_rgb, param_grads, d_points) },
            _ => self.backward_body(sc, d_sdf, d_rgb, param_grads, d_points),
        }
        Ok(())
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx2,fma")]
    unsafe fn backward_avx512(
        &self,
        sc: &mut FieldScratch,
        d_sdf: &[f32],
        d_rgb: &[[f32; 3]],
        param_grads: Option<&mut FieldGrads>,
        d_points: Option<&mut [[f32; 3]]>,
    ) {
        self.backward_body(sc, d_sdf, d_rgb, param_grads, d_points)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn backward_avx2(
        &self,
        sc: &mut FieldScratch,
        d_sdf: &[f32],
        d_rgb: &[[f32; 3]],
        param_grads: Option<&mut FieldGrads>,
        d_points: Option<&mut [[f32; 3]]>,
    ) {
        self.backward_body(sc, d_sdf, d_rgb, param_grads, d_points)
    }

    /// The backward after its argument checks (compiled per ISA, see [`Field::forward_impl`]).
    #[inline(always)]
    fn backward_body(
        &self,
        sc: &mut FieldScratch,
        d_sdf: &[f32],
        d_rgb: &[[f32; 3]],
        mut param_grads: Option<&mut FieldGrads>,
        mut d_points: Option<&mut [[f32; 3]]>,
    ) {
        if sc.colour == ColourPass::Subset {
            self.backward_subset_body(sc, d_sdf, d_rgb, param_grads, d_points);
            return;
        }
        let n = sc.n;
        let want_params = param_grads.is_some();
        let want_points = d_points.is_some();
        let isa = self.isa;
        let d = self.cfg.encoding_dim();
        let (ds, hs, s_all) = (d * TILE, HIDDEN * TILE, sc.n_tiles * TILE);
        self.sdf_mlp.transposed_weights(&mut sc.wt_sdf);
        self.colour_mlp.transposed_weights(&mut sc.wt_col);
        grow(&mut sc.d_sdf_out, s_all);
        grow(&mut sc.d_col_out, 3 * s_all);
        // Hidden gradients persist over the chunk only when the weight gradients need them.
        let dh_len = if want_params { HIDDEN * s_all } else { hs };
        for v in [&mut sc.d_sdf_h1, &mut sc.d_sdf_h2, &mut sc.d_col_h1, &mut sc.d_col_h2] {
            grow(v, dh_len);
        }
        grow(&mut sc.d_feat, 2 * ds);
        grow(&mut sc.d_norm, 3 * TILE);
        for t in 0..sc.n_tiles {
            let active = &sc.active[t * TILE..(t + 1) * TILE];
            let dst = &mut sc.d_sdf_out[t * TILE..(t + 1) * TILE];
            let dct = &mut sc.d_col_out[t * 3 * TILE..(t + 1) * 3 * TILE];
            for s in 0..TILE {
                let i = t * TILE + s;
                let on = i < n && active[s];
                dst[s] = if on { d_sdf[i] } else { 0.0 };
                for c in 0..3 {
                    dct[c * TILE + s] = if on { d_rgb[i][c] } else { 0.0 };
                }
            }
            let th = if want_params { t } else { 0 };
            let pts = &sc.pts[t * 3 * TILE..(t + 1) * 3 * TILE];
            let d_norm = &mut sc.d_norm[..3 * TILE];
            d_norm.fill(0.0);
            let parts = [
                (
                    &self.geometry,
                    &self.sdf_mlp,
                    &sc.wt_sdf,
                    1usize,
                    &sc.geo_dfeat,
                    &sc.sdf_h1,
                    &sc.sdf_h2,
                    &sc.sdf_out,
                    &mut sc.d_sdf_out,
                    &mut sc.d_sdf_h1,
                    &mut sc.d_sdf_h2,
                ),
                (
                    &self.colour,
                    &self.colour_mlp,
                    &sc.wt_col,
                    3usize,
                    &sc.col_dfeat,
                    &sc.col_h1,
                    &sc.col_h2,
                    &sc.col_out,
                    &mut sc.d_col_out,
                    &mut sc.d_col_h1,
                    &mut sc.d_col_h2,
                ),
            ];
            for (pi, (enc, mlp, wt, n_o, dfeat, h1, h2, out, d_out, d_h1, d_h2)) in parts.into_iter().enumerate() {
                let d_feat = &mut sc.d_feat[pi * ds..(pi + 1) * ds];
                mlp.backward_tile(
                    isa,
                    wt,
                    &h1[t * hs..(t + 1) * hs],
                    &h2[t * hs..(t + 1) * hs],
                    &out[t * n_o * TILE..(t + 1) * n_o * TILE],
                    &mut d_out[t * n_o * TILE..(t + 1) * n_o * TILE],
                    &mut d_h2[th * hs..(th + 1) * hs],
                    &mut d_h1[th * hs..(th + 1) * hs],
                    Some(d_feat),
                );
                let d_feat = &sc.d_feat[pi * ds..(pi + 1) * ds];
                if want_points {
                    let dfeat = &dfeat[2 * t * ds..2 * (t + 1) * ds];
                    accumulate_point_grad(enc.layout.features, enc.layout.levels.len(), d_feat, dfeat, d_norm);
                }
            }
            if let Some(g) = param_grads.as_deref_mut() {
                let (dg, dc) = sc.d_feat[..2 * ds].split_at(ds);
                backward_tile_tables_pair(
                    isa,
                    [&self.geometry, &self.colour],
                    pts,
                    active,
                    [dg, dc],
                    [&mut g.geo, &mut g.col],
                );
            }
            if let Some(dp) = d_points.as_deref_mut() {
                for s in 0..TILE.min(n - t * TILE) {
                    dp[t * TILE + s] = [0, 1, 2].map(|a| d_norm[a * TILE + s] * self.inv_side);
                }
            }
        }
        if let Some(g) = param_grads {
            self.decoder_param_grads(sc, sc.n_tiles, g);
        }
    }

    /// Both decoders' weight gradients from the activations a backward left in `sc`: the SDF decoder
    /// over every tile, the colour decoder over `colour_tiles` (all, or the compacted kept ones).
    #[inline(always)]
    fn decoder_param_grads(&self, sc: &FieldScratch, colour_tiles: usize, g: &mut FieldGrads) {
        self.sdf_mlp.param_grads_tiles(
            self.isa,
            sc.n_tiles,
            &sc.geo_feat,
            &sc.sdf_h1,
            &sc.sdf_h2,
            &sc.d_sdf_out,
            &sc.d_sdf_h2,
            &sc.d_sdf_h1,
            &mut g.sdf_mlp,
        );
        self.colour_mlp.param_grads_tiles(
            self.isa,
            colour_tiles,
            &sc.col_feat,
            &sc.col_h1,
            &sc.col_h2,
            &sc.d_col_out,
            &sc.d_col_h2,
            &sc.d_col_h1,
            &mut g.col_mlp,
        );
    }

    /// The backward of a two-pass forward: the geometry over every tile, then the colour over the
    /// compacted tiles of the kept samples, whose point gradients are added to their samples'.
    #[inline(always)]
    fn backward_subset_body(
        &self,
        sc: &mut FieldScratch,
        d_sdf: &[f32],
        d_rgb: &[[f32; 3]],
        mut param_grads: Option<&mut FieldGrads>,
        mut d_points: Option<&mut [[f32; 3]]>,
    ) {
        let n = sc.n;
        let want_params = param_grads.is_some();
        let isa = self.isa;
        let d = self.cfg.encoding_dim();
        let (ds, hs) = (d * TILE, HIDDEN * TILE);
        let (nt, nct) = (sc.n_tiles, sc.n_col_tiles);
        self.sdf_mlp.transposed_weights(&mut sc.wt_sdf);
        self.colour_mlp.transposed_weights(&mut sc.wt_col);
        grow(&mut sc.d_sdf_out, nt * TILE);
        grow(&mut sc.d_col_out, 3 * nct * TILE);
        // Hidden gradients persist over the chunk only when the weight gradients need them.
        let (dh_geo, dh_col) = if want_params { (HIDDEN * nt * TILE, HIDDEN * nct * TILE) } else { (hs, hs) };
        grow(&mut sc.d_sdf_h1, dh_geo);
        grow(&mut sc.d_sdf_h2, dh_geo);
        grow(&mut sc.d_col_h1, dh_col);
        grow(&mut sc.d_col_h2, dh_col);
        grow(&mut sc.d_feat, ds);
        grow(&mut sc.d_norm, 3 * TILE);
        let (n_f, n_l) = (self.geometry.layout.features, self.geometry.layout.levels.len());
        for t in 0..nt {
            let active = &sc.active[t * TILE..(t + 1) * TILE];
            let dst = &mut sc.d_sdf_out[t * TILE..(t + 1) * TILE];
            for s in 0..TILE {
                let i = t * TILE + s;
                dst[s] = if i < n && active[s] { d_sdf[i] } else { 0.0 };
            }
            let th = if want_params { t } else { 0 };
            let d_feat = &mut sc.d_feat[..ds];
            self.sdf_mlp.backward_tile(
                isa,
                &sc.wt_sdf,
                &sc.sdf_h1[t * hs..(t + 1) * hs],
                &sc.sdf_h2[t * hs..(t + 1) * hs],
                &sc.sdf_out[t * TILE..(t + 1) * TILE],
                &mut sc.d_sdf_out[t * TILE..(t + 1) * TILE],
                &mut sc.d_sdf_h2[th * hs..(th + 1) * hs],
                &mut sc.d_sdf_h1[th * hs..(th + 1) * hs],
                Some(d_feat),
            );
            let d_feat = &sc.d_feat[..ds];
            if let Some(dp) = d_points.as_deref_mut() {
                let d_norm = &mut sc.d_norm[..3 * TILE];
                d_norm.fill(0.0);
                accumulate_point_grad(n_f, n_l, d_feat, &sc.geo_dfeat[2 * t * ds..2 * (t + 1) * ds], d_norm);
                for s in 0..TILE.min(n - t * TILE) {
                    dp[t * TILE + s] = [0, 1, 2].map(|a| d_norm[a * TILE + s] * self.inv_side);
                }
            }
            if let Some(g) = param_grads.as_deref_mut() {
                let pts = &sc.pts[t * 3 * TILE..(t + 1) * 3 * TILE];
                self.geometry.backward_tile_table(isa, pts, active, d_feat, &mut g.geo);
            }
        }
        for ct in 0..nct {
            let idx = &sc.col_idx[ct * TILE..(ct + 1) * TILE];
            let dct = &mut sc.d_col_out[ct * 3 * TILE..(ct + 1) * 3 * TILE];
            for (slot, &i) in idx.iter().enumerate() {
                for c in 0..3 {
                    dct[c * TILE + slot] = if i != u32::MAX { d_rgb[i as usize][c] } else { 0.0 };
                }
            }
            let th = if want_params { ct } else { 0 };
            let d_feat = &mut sc.d_feat[..ds];
            self.colour_mlp.backward_tile(
                isa,
                &sc.wt_col,
                &sc.col_h1[ct * hs..(ct + 1) * hs],
                &sc.col_h2[ct * hs..(ct + 1) * hs],
                &sc.col_out[ct * 3 * TILE..(ct + 1) * 3 * TILE],
                &mut sc.d_col_out[ct * 3 * TILE..(ct + 1) * 3 * TILE],
                &mut sc.d_col_h2[th * hs..(th + 1) * hs],
                &mut sc.d_col_h1[th * hs..(th + 1) * hs],
                Some(d_feat),
            );
            let d_feat = &sc.d_feat[..ds];
            if let Some(dp) = d_points.as_deref_mut() {
                let d_norm = &mut sc.d_norm[..3 * TILE];
                d_norm.fill(0.0);
                accumulate_point_grad(n_f, n_l, d_feat, &sc.col_dfeat[2 * ct * ds..2 * (ct + 1) * ds], d_norm);
                for (slot, &i) in idx.iter().enumerate() {
                    if i != u32::MAX {
                        let p = &mut dp[i as usize];
                        for a in 0..3 {
                            p[a] += d_norm[a * TILE + slot] * self.inv_side;
                        }
                    }
                }
            }
            if let Some(g) = param_grads.as_deref_mut() {
                let pts = &sc.col_pts[ct * 3 * TILE..(ct + 1) * 3 * TILE];
                let active = &sc.col_active[ct * TILE..(ct + 1) * TILE];
                self.colour.backward_tile_table(isa, pts, active, d_feat, &mut g.col);
            }
        }
        if let Some(g) = param_grads {
            self.decoder_param_grads(sc, nct, g);
        }
    }

    /// SDF (truncation units) of many points, in parallel over fixed chunks on the current rayon pool
    /// (for meshing). Points outside the box get the decoder's value at zero features; test them with
    /// [`Field::normalise`] or the box if that matters.
    pub fn query_sdf_batch(&self, points_world: &[[f32; 3]], out: &mut [f32]) -> Result<(), FieldError> {
        if out.len() != points_world.len() {
            return Err(FieldError::LengthMismatch {
                what: "query_sdf_batch out",
                expected: points_world.len(),
                got: out.len(),
            });
        }
        const CHUNK: usize = 16 * TILE;
        points_world.par_chunks(CHUNK).zip(out.par_chunks_mut(CHUNK)).for_each_init(FieldScratch::new, |sc, (p, o)| {
            self.forward_sdf(p, sc);
            o.copy_from_slice(sc.sdf());
        });
        Ok(())
    }

    /// Colour of many points, in parallel over fixed chunks (mesh vertex colours, docs/model.md §Meshing).
    pub fn query_rgb_batch(&self, points_world: &[[f32; 3]], out: &mut [[f32; 3]]) -> Result<(), FieldError> {
        if out.len() != points_world.len() {
            return Err(FieldError::LengthMismatch {
                what: "query_rgb_batch out",
                expected: points_world.len(),
                got: out.len(),
            });
        }
        const CHUNK: usize = 16 * TILE;
        points_world.par_chunks(CHUNK).zip(out.par_chunks_mut(CHUNK)).for_each_init(FieldScratch::new, |sc, (p, o)| {
            self.forward(p, sc, BackwardNeeds::NONE);
            o.copy_from_slice(sc.rgb());
        });
        Ok(())
    }
}

/// Zeroes the lanes of inactive samples in every row of a tile block.
#[inline(always)]
fn zero_inactive(rows: &mut [f32], active: &[bool]) {
    for row in rows.chunks_exact_mut(TILE) {
        for (v, &a) in row.iter_mut().zip(active) {
            if !a {
                *v = 0.0;
            }
        }
    }
}

/// `d_norm[axis][s] += Σ_k d_feat[k][s] · ∂feat_k/∂x_axis[s]` over the two axes of each plane.
#[inline(always)]
fn accumulate_point_grad(f_n: usize, levels: usize, d_feat: &[f32], dfeat: &[f32], d_norm: &mut [f32]) {
    for l in 0..levels {
        for (p, &(a, b)) in PLANE_AXES.iter().enumerate() {
            for f in 0..f_n {
                let k = (l * 3 + p) * f_n + f;
                let g = &d_feat[k * TILE..(k + 1) * TILE];
                let du = &dfeat[2 * k * TILE..(2 * k + 1) * TILE];
                let dv = &dfeat[(2 * k + 1) * TILE..(2 * k + 2) * TILE];
                let (lo, hi) = d_norm.split_at_mut(b * TILE);
                let (ra, rb) = (&mut lo[a * TILE..(a + 1) * TILE], &mut hi[..TILE]);
                for s in 0..TILE {
                    ra[s] += g[s] * du[s];
                    rb[s] += g[s] * dv[s];
                }
            }
        }
    }
}
