//! Rendering colour and depth images from a field at any pose (paper eq. (3) with
//! the training weights, docs/model.md §Sampling and rendering), PNG output, and PSNR.
//!
//! No depth guidance exists at render time, so each pixel takes two passes: a coarse pass of
//! samples at the bin centres of [near, far] locates the first + → − SDF crossing; a fine pass of
//! samples in [t₀ − 1.2·tr, t₀ + 1.2·tr] around it is then rendered with the training weights, so
//! depth and colour are what the losses saw. Pixels without any crossing get depth 0 (no surface)
//! and the coarse pass's colour.

use crate::composite::{CompositeParams, LossScale, RaySamples, RayTarget, RayWork, composite_ray, first_crossing};
use crate::sampling::stratified;
use crate::{FieldSamples, GradNeeds, RenderConfig, RenderError, RenderField};
use rayon::prelude::*;
use s3slam_math::{PinholeCamera, Se3, Vec3};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Settings of image rendering (sampling bounds, tr, β and the cut come from [`RenderConfig`]).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ImageRenderConfig {
    /// Samples of the coarse pass over [near, far] (128 → 7.8 cm spacing over 10 m: finer than
    /// the 2·tr = 20 cm over which a trained SDF crosses zero).
    pub coarse_samples: usize,
    /// Samples of the fine pass in [t₀ − 1.2·tr, t₀ + 1.2·tr] (32 → 7.5 mm spacing at tr = 10 cm).
    pub fine_samples: usize,
    /// Pixels per parallel work item (8 × 128 coarse samples keeps the field scratch small).
    pub chunk_pixels: usize,
}

impl Default for ImageRenderConfig {
    fn default() -> Self {
        Self { coarse_samples: 128, fine_samples: 32, chunk_pixels: 8 }
    }
}

/// A rendered view: row-major colour in [0, 1] and depth along z in metres (0 = no surface).
#[derive(Clone, Debug, PartialEq)]
pub struct RenderedView {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Colour per pixel in [0, 1].
    pub rgb: Vec<[f32; 3]>,
    /// Depth per pixel (m); 0 where no surface was found.
    pub depth_m: Vec<f32>,
}

impl RenderedView {
    /// Colour quantised to 8 bits (round to nearest, clamped).
    pub fn rgb8(&self) -> Vec<[u8; 3]> {
        self.rgb.iter().map(|c| c.map(unit_to_u8)).collect()
    }

    /// Writes the colour as an 8-bit RGB PNG.
    pub fn write_rgb_png(&self, path: &Path) -> Result<(), RenderError> {
        write_rgb_png(path, self.width, self.height, &self.rgb8())
    }

    /// Writes the depth as a 16-bit PNG of `depth_m · scale` (scale 1000: millimetres; 0 = none).
    pub fn write_depth_png(&self, path: &Path, scale: f32) -> Result<(), RenderError> {
        write_depth_png(path, self.width, self.height, &self.depth_m, scale)
    }
}

fn unit_to_u8(x: f32) -> u8 {
    if x.is_finite() { (x.clamp(0.0, 1.0) * 255.0).round() as u8 } else { 0 }
}

/// Writes 8-bit RGB pixels (row-major) as a PNG.
pub fn write_rgb_png(path: &Path, width: u32, height: u32, rgb: &[[u8; 3]]) -> Result<(), RenderError> {
    check_size(width, height, rgb.len())?;
    let bytes: Vec<u8> = rgb.iter().flatten().copied().collect();
    image::save_buffer(path, &bytes, width, height, image::ExtendedColorType::Rgb8)
        .map_err(|source| RenderError::ImageWrite { path: path.to_path_buf(), source })
}

/// Writes depth (m) as a 16-bit greyscale PNG of `round(depth_m · scale)`, saturating at 65535;
/// non-finite and non-positive depths become 0.
pub fn write_depth_png(path: &Path, width: u32, height: u32, depth_m: &[f32], scale: f32) -> Result<(), RenderError> {
    check_size(width, height, depth_m.len())?;
    if !(scale.is_finite() && scale > 0.0) {
        return Err(RenderError::BadConfig(format!("depth PNG scale must be finite and > 0, got {scale}")));
    }
    let data: Vec<u16> = depth_m
        .iter()
        .map(|&d| if d.is_finite() && d > 0.0 { (d * scale).round().min(65535.0) as u16 } else { 0 })
        .collect();
    let img = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(width, height, data)
        .ok_or(RenderError::ImageSize((width * height) as usize, depth_m.len()))?;
    img.save(path).map_err(|source| RenderError::ImageWrite { path: path.to_path_buf(), source })
}

fn check_size(width: u32, height: u32, n: usize) -> Result<(), RenderError> {
    let expected = width as usize * height as usize;
    if expected != n || expected == 0 {
        return Err(RenderError::ImageSize(expected, n));
    }
    Ok(())
}

/// 8-bit colours to [0, 1].
pub fn rgb8_to_unit(rgb: &[[u8; 3]]) -> Vec<[f32; 3]> {
    rgb.iter().map(|c| c.map(|v| v as f32 / 255.0)).collect()
}

/// Per-work-item buffers.
struct ChunkState<S> {
    scratch: S,
    out: FieldSamples<f32>,
    t: Vec<f32>,
    points: Vec<[f32; 3]>,
    work: RayWork<f32>,
    surface: Vec<Option<f32>>,
    fine_rays: Vec<usize>,
}

/// Renders colour and depth of `camera` at `world_from_cam` from `field`, in parallel over pixel
/// chunks (deterministic: no randomness, independent of the thread count).
pub fn render_image<F: RenderField<f32>>(
    field: &F,
    camera: &PinholeCamera,
    world_from_cam: &Se3,
    render: &RenderConfig,
    cfg: &ImageRenderConfig,
) -> Result<RenderedView, RenderError> {
    render.validate()?;
    camera.validate().map_err(|e| RenderError::BadConfig(format!("camera: {e}")))?;
    if !world_from_cam.is_finite() {
        return Err(RenderError::NonFinitePose { index: 0 });
    }
    if cfg.coarse_samples < 2 || cfg.fine_samples == 0 || cfg.chunk_pixels == 0 {
        return Err(RenderError::BadConfig(format!(
            "image render needs coarse_samples >= 2, fine_samples >= 1, chunk_pixels >= 1 (got {cfg:?})"
        )));
    }
    let (w, h) = (camera.width as usize, camera.height as usize);
    let mut rgb = vec![[0.0f32; 3]; w * h];
    let mut depth = vec![0.0f32; w * h];
    let cp = CompositeParams::<f32>::new(render);
    let zero_scale = LossScale { color: 0.0, depth: 0.0, sdf: 0.0, free_space: 0.0 };
    let (near, far) = (render.near_m as f32, render.far_m as f32);
    let band = (render.band_half_width_tr * render.trunc_m) as f32;
    let rot = world_from_cam.rotation.matrix();
    let origin = world_from_cam.translation.map(|x| x as f32);
    let ray_world = |pixel: usize| -> [f32; 3] {
        // The training rays' f32 direction (crate::batch::pixel_dir_cam), rotated in f64.
        let d = crate::batch::pixel_dir_cam(camera, (pixel % w) as f64, (pixel / w) as f64);
        let d: Vec3 = rot * Vec3::new(d[0] as f64, d[1] as f64, d[2] as f64);
        [d.x as f32, d.y as f32, d.z as f32]
    };
    let (mc, mf, chunk) = (cfg.coarse_samples, cfg.fine_samples, cfg.chunk_pixels);

    let results: Vec<Result<(), RenderError>> = rgb
        .par_chunks_mut(chunk)
        .zip(depth.par_chunks_mut(chunk))
        .enumerate()
        .map_init(
            || ChunkState {
                scratch: field.new_scratch(),
                out: FieldSamples::default(),
                t: Vec::new(),
                points: Vec::new(),
                work: RayWork::new(mc.max(mf)),
                surface: Vec::new(),
                fine_rays: Vec::new(),
            },
            |st, (c, (rgb_out, depth_out))| -> Result<(), RenderError> {
                let first = c * chunk;
                let n = rgb_out.len();
                let target = RayTarget { rgb: [0.0; 3], depth_m: None };
                // Coarse pass.
                st.t.resize(n * mc, 0.0);
                st.points.resize(n * mc, [0.0; 3]);
                for k in 0..n {
                    let d = ray_world(first + k);
                    stratified(near, far, &mut st.t[k * mc..(k + 1) * mc], None);
                    for i in k * mc..(k + 1) * mc {
                        st.points[i] = std::array::from_fn(|a| origin[a] + st.t[i] * d[a]);
                    }
                }
                st.out.resize(n * mc);
                field.forward(&st.points, &mut st.scratch, GradNeeds::NONE, &mut st.out)?;
                st.surface.clear();
                st.fine_rays.clear();
                for k in 0..n {
                    let r = k * mc..(k + 1) * mc;
                    let s = RaySamples {
                        t: &st.t[r.clone()],
                        sdf: &st.out.sdf[r.clone()],
                        rgb: &st.out.rgb[r.clone()],
                        inside: &st.out.inside[r],
                        colour_kept: None,
                    };
                    let surface = first_crossing(&s);
                    if surface.is_none() {
                        let o = composite_ray(&cp, &s, &target, &zero_scale, &mut st.work, None);
                        rgb_out[k] = o.rgb;
                        depth_out[k] = 0.0;
                    } else {
                        st.fine_rays.push(k);
                    }
                    st.surface.push(surface);
                }
                if st.fine_rays.is_empty() {
                    return Ok(());
                }
                // Fine pass around each crossing.
                let nf = st.fine_rays.len();
                st.t.resize(nf * mf, 0.0);
                st.points.resize(nf * mf, [0.0; 3]);
                for (j, &k) in st.fine_rays.iter().enumerate() {
                    let t0 = st.surface[k].unwrap_or(near);
                    let lo = (t0 - band).max(near);
                    let d = ray_world(first + k);
                    stratified(lo, (t0 + band).max(lo), &mut st.t[j * mf..(j + 1) * mf], None);
                    for i in j * mf..(j + 1) * mf {
                        st.points[i] = std::array::from_fn(|a| origin[a] + st.t[i] * d[a]);
                    }
                }
                st.out.resize(nf * mf);
                field.forward(&st.points[..nf * mf], &mut st.scratch, GradNeeds::NONE, &mut st.out)?;
                for (j, &k) in st.fine_rays.iter().enumerate() {
                    let r = j * mf..(j + 1) * mf;
                    let s = RaySamples {
                        t: &st.t[r.clone()],
                        sdf: &st.out.sdf[r.clone()],
                        rgb: &st.out.rgb[r.clone()],
                        inside: &st.out.inside[r],
                        colour_kept: None,
                    };
                    let o = composite_ray(&cp, &s, &target, &zero_scale, &mut st.work, None);
                    rgb_out[k] = o.rgb;
                    depth_out[k] = if o.depth_m.is_finite() && o.weight_sum > 0.0 { o.depth_m } else { 0.0 };
                }
                Ok(())
            },
        )
        .collect();
    results.into_iter().collect::<Result<(), _>>()?;
    Ok(RenderedView { width: camera.width, height: camera.height, rgb, depth_m: depth })
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::needless_range_loop)]
mod tests {
    use super::*;
    use crate::synthetic::{sphere_colour, sphere_depth, sphere_room};
    use s3slam_math::So3;

    fn setup() -> (crate::AnalyticField, PinholeCamera, Se3, RenderConfig) {
        let f = sphere_room(Vec3::new(0.3, -0.2, 0.5), 2.0, 5.0);
        let cam = PinholeCamera::new(40, 30, 30.0, 30.0, 19.5, 14.5).unwrap();
        let pose = Se3::new(So3::exp(&Vec3::new(0.3, -0.5, 0.2)), Vec3::new(0.5, 0.1, 0.2));
        let cfg = RenderConfig { far_m: 6.0, ..RenderConfig::default() };
        (f, cam, pose, cfg)
    }

    #[test]
    fn renders_the_analytic_room_accurately() {
        let (f, cam, pose, cfg) = setup();
        let view = render_image(&f, &cam, &pose, &cfg, &ImageRenderConfig::default()).unwrap();
        let (mut max_dz, mut max_dc) = (0.0f64, 0.0f64);
        for row in 0..cam.height {
            for col in 0..cam.width {
                let i = (row * cam.width + col) as usize;
                let d = crate::batch::pixel_dir_cam(&cam, col as f64, row as f64).map(|x| x as f64);
                let d = Vec3::new(d[0], d[1], d[2]);
                let z = sphere_depth(&f, &pose, &d);
                max_dz = max_dz.max((view.depth_m[i] as f64 - z).abs());
                let c = sphere_colour(&f, &pose.transform_point(&(d * z)));
                for k in 0..3 {
                    max_dc = max_dc.max((view.rgb[i][k] - c[k]).abs() as f64);
                }
            }
        }
        assert!(max_dz < 2e-3, "depth error {max_dz} m");
        assert!(max_dc < 2e-2, "colour error {max_dc}");
    }

    #[test]
    fn misses_get_zero_depth_and_threads_do_not_matter() {
        let (mut f, cam, _, cfg) = setup();
        // A ball seen from outside: the image corners miss it.
        f.room = false;
        f.params[3] = 0.5;
        let pose = Se3::new(So3::identity(), Vec3::new(0.3, -0.2, -1.5));
        let render = |threads| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| render_image(&f, &cam, &pose, &cfg, &ImageRenderConfig::default()).unwrap())
        };
        let view = render(1);
        assert_eq!(view, render(3));
        assert_eq!(view.depth_m[0], 0.0);
        let centre = (15 * 40 + 20) as usize;
        assert!((view.depth_m[centre] - 1.5).abs() < 5e-3, "{}", view.depth_m[centre]);
    }

    #[test]
    fn png_round_trip() {
        let dir = std::env::temp_dir().join(format!("s3slam-render-png-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let view = RenderedView {
            width: 2,
            height: 1,
            rgb: vec![[0.0, 0.5, 1.0], [1.0, 0.25, 0.0]],
            depth_m: vec![1.2345, 0.0],
        };
        view.write_rgb_png(&dir.join("c.png")).unwrap();
        view.write_depth_png(&dir.join("d.png"), 1000.0).unwrap();
        let c = image::open(dir.join("c.png")).unwrap().to_rgb8();
        assert_eq!(c.get_pixel(0, 0).0, [0, 128, 255]);
        assert_eq!(c.get_pixel(1, 0).0, [255, 64, 0]);
        let d = image::open(dir.join("d.png")).unwrap().to_luma16();
        assert_eq!(d.get_pixel(0, 0).0, [1235]);
        assert_eq!(d.get_pixel(1, 0).0, [0]);
        assert!(view.write_rgb_png(&dir.join("missing-dir/x.png")).is_err());
        assert!(write_rgb_png(&dir.join("bad.png"), 3, 1, &[[0; 3]; 2]).is_err());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
