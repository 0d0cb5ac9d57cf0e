//! Entry points for fuzzing the input parsers: each [`Target`] takes arbitrary bytes,
//! runs them through the same parse functions the file readers call, and checks what an `Ok` result
//! and an `Err` must satisfy. The cargo-fuzz targets in `fuzz/`, the property tests and the
//! regression-file test all go through [`check`], so the invariants are written once.
//!
//! A parser may reject any input; it must never panic, and what it accepts must be usable: finite
//! poses that are rotations, valid meshes and cameras, images whose buffers match their size. Every
//! error must name its source, here the placeholder [`SOURCE_NAME`].

use crate::formats::{
    DepthCodec, MAX_IMAGE_SIDE_PX, decode_colour, decode_depth, image_size_of, parse_cam_params, parse_image_list,
    parse_pose_text, scannet, seven_scenes, tum,
};
use crate::trajectory::{MissingPoses, TrajectoryFormat, TrajectoryReadOptions, format_tum, parse_trajectory};
use crate::{DatasetFormat, IoError, ReaderOptions, open_dataset, parse_ply};
use s3slam_math::{PinholeCamera, Se3};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

/// The name given to in-memory inputs; every parse error must contain it.
pub const SOURCE_NAME: &str = "<fuzz-input>";

/// One parser (or family of small parsers) under test.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Target {
    /// [`parse_ply`](crate::parse_ply): ASCII and binary PLY.
    Ply,
    /// [`parse_trajectory`]: TUM, 4×4 and 3×4 matrix lines; the first byte picks the options.
    Trajectory,
    /// Pose and intrinsics files: 7-Scenes/ScanNet pose, 7-Scenes 3×3 K, ScanNet 4×4 K,
    /// `cam_params.json`; the first byte picks the parser.
    MatrixFiles,
    /// TUM `rgb.txt`/`depth.txt` lists and their association: the input is split at the first
    /// `0xFF` byte into the colour list and the depth list.
    TumLists,
    /// PNG/JPEG decoding as colour and as depth, and the header-only size.
    Image,
    /// The whole frame path: a one-frame 7-Scenes or ScanNet folder holding the input's colour and
    /// depth files, opened and decoded, size checks included. Byte 0 picks the layout, bytes 1..3
    /// (little-endian u16) the colour file's length; the rest is colour then depth.
    Frame,
}

impl Target {
    /// Every target.
    pub const ALL: [Target; 6] =
        [Self::Ply, Self::Trajectory, Self::MatrixFiles, Self::TumLists, Self::Image, Self::Frame];

    /// The name of the target (and of its cargo-fuzz binary and regression folder).
    pub fn name(self) -> &'static str {
        match self {
            Self::Ply => "ply",
            Self::Trajectory => "trajectory",
            Self::MatrixFiles => "matrix_files",
            Self::TumLists => "tum_lists",
            Self::Image => "image",
            Self::Frame => "frame",
        }
    }

    /// The target of a name.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|t| t.name() == name)
    }
}

/// What a parser did with an input that broke no invariant.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Outcome {
    /// It returned a result, and the result is valid.
    Accepted,
    /// It returned an error naming the source.
    Rejected,
}

/// Runs `data` through `target`. `Ok` when the parser rejected the input with an error naming its
/// source, or accepted it with a result that holds up; `Err` describes a broken invariant. A panic
/// is a bug in the parser (the fuzzer and the tests report it as such).
pub fn check(target: Target, data: &[u8]) -> Result<Outcome, String> {
    let name = Path::new(SOURCE_NAME);
    match target {
        Target::Ply => ply(data, name),
        Target::Trajectory => trajectory(data, name),
        Target::MatrixFiles => matrix_files(data, name),
        Target::TumLists => tum_lists(data, name),
        Target::Image => image(data, name),
        Target::Frame => frame(data),
    }
}

/// An error must name its source.
fn named(e: &IoError, name: &Path) -> Result<Outcome, String> {
    let text = e.to_string();
    if text.contains(&*name.to_string_lossy()) {
        Ok(Outcome::Rejected)
    } else {
        Err(format!("error does not name its source: {text}"))
    }
}

/// A parse result: an `Ok` goes to `accept`, an `Err` must name the source.
fn judge<T>(
    r: Result<T, IoError>,
    name: &Path,
    accept: impl FnOnce(T) -> Result<(), String>,
) -> Result<Outcome, String> {
    match r {
        Ok(v) => accept(v).map(|()| Outcome::Accepted),
        Err(e) => named(&e, name),
    }
}

fn text_of(data: &[u8]) -> std::borrow::Cow<'_, str> {
    String::from_utf8_lossy(data)
}

fn pose_ok(p: &Se3, what: &str) -> Result<(), String> {
    if !p.is_finite() {
        return Err(format!("{what}: accepted a non-finite pose {p:?}"));
    }
    let r = p.rotation.matrix();
    let err = (r.transpose() * r - s3slam_math::Mat3::identity()).abs().max();
    if !(err < 1e-9 && (r.determinant() - 1.0).abs() < 1e-9) {
        return Err(format!("{what}: accepted a rotation that is not orthonormal (error {err:e}): {r:?}"));
    }
    Ok(())
}

fn camera_ok(c: &PinholeCamera, width: u32, height: u32) -> Result<(), String> {
    c.validate().map_err(|e| format!("accepted an invalid camera {c:?}: {e}"))?;
    if (c.width, c.height) != (width, height) {
        return Err(format!("camera {c:?} is not {width}x{height}"));
    }
    Ok(())
}

fn ply(data: &[u8], name: &Path) -> Result<Outcome, String> {
    judge(parse_ply(data, name), name, |mesh| {
        mesh.validate().map_err(|d| format!("accepted an invalid mesh: {d}"))?;
        // A header's counts were checked against the bytes, so nothing read can outgrow the input.
        if mesh.positions.len() > data.len() || mesh.faces.len() > data.len() {
            return Err(format!(
                "{} vertices and {} faces from {} bytes",
                mesh.positions.len(),
                mesh.faces.len(),
                data.len()
            ));
        }
        // What was read is written and read back unchanged.
        let bytes = crate::encode_ply(&mesh, name).map_err(|e| format!("an accepted mesh cannot be written: {e}"))?;
        match parse_ply(&bytes, name) {
            Ok(back) if back == mesh => Ok(()),
            Ok(_) => Err("the mesh changed in a write/read round trip".into()),
            Err(e) => Err(format!("the written mesh does not read back: {e}")),
        }
    })
}

fn trajectory(data: &[u8], name: &Path) -> Result<Outcome, String> {
    let Some((&sel, rest)) = data.split_first() else { return Ok(Outcome::Rejected) };
    let format =
        [None, Some(TrajectoryFormat::Tum), Some(TrajectoryFormat::Matrix4x4), Some(TrajectoryFormat::Matrix3x4)]
            [(sel & 3) as usize];
    let missing = if sel & 4 == 0 { MissingPoses::Reject } else { MissingPoses::Skip };
    let fps = [None, Some(30.0), Some(0.0), Some(f64::NAN)][((sel >> 3) & 3) as usize];
    let opts = TrajectoryReadOptions { format, fps, missing };
    judge(parse_trajectory(&text_of(rest), name, &opts), name, |f| {
        if f.trajectory.is_empty() {
            return Err("accepted an empty trajectory".into());
        }
        for (i, p) in f.trajectory.poses.iter().enumerate() {
            if !p.timestamp.is_finite() {
                return Err(format!("pose {i}: non-finite timestamp {}", p.timestamp));
            }
            pose_ok(&p.world_from_cam, &format!("pose {i}"))?;
        }
        // What was read can be written and read back with the same timestamps.
        let back = parse_trajectory(&format_tum(&f.trajectory), name, &TrajectoryReadOptions::default())
            .map_err(|e| format!("the TUM text of an accepted trajectory does not read back: {e}"))?;
        if back.trajectory.timestamps() != f.trajectory.timestamps() {
            return Err("timestamps changed in a TUM round trip".into());
        }
        for (i, (a, b)) in f.trajectory.poses.iter().zip(&back.trajectory.poses).enumerate() {
            let (ma, mb) = (a.world_from_cam.to_matrix4(), b.world_from_cam.to_matrix4());
            // Rotation entries agree to rounding; translations are written exactly.
            let rot = (ma.fixed_view::<3, 3>(0, 0) - mb.fixed_view::<3, 3>(0, 0)).abs().max();
            if rot.is_nan() || rot >= 1e-12 || a.world_from_cam.translation != b.world_from_cam.translation {
                return Err(format!("pose {i} changed in a TUM round trip (rotation by {rot:e})"));
            }
        }
        Ok(())
    })
}

fn matrix_files(data: &[u8], name: &Path) -> Result<Outcome, String> {
    let Some((&sel, rest)) = data.split_first() else { return Ok(Outcome::Rejected) };
    let text = text_of(rest);
    let (w, h) = (64, 48);
    match sel % 5 {
        0 => judge(parse_pose_text(&text, name), name, |p| pose_ok(&p, "pose file")),
        1 => judge(scannet::parse_pose(&text, name), name, |p| p.map_or(Ok(()), |p| pose_ok(&p, "ScanNet pose"))),
        2 => judge(seven_scenes::parse_intrinsics(&text, name, w, h), name, |c| camera_ok(&c, w, h)),
        3 => judge(scannet::parse_intrinsics(&text, name, w, h), name, |c| camera_ok(&c, w, h)),
        _ => judge(parse_cam_params(&text, name, 1000.0), name, |(c, scale)| {
            camera_ok(&c, c.width, c.height)?;
            if scale.is_finite() && scale > 0.0 { Ok(()) } else { Err(format!("accepted depth scale {scale}")) }
        }),
    }
}

fn tum_lists(data: &[u8], name: &Path) -> Result<Outcome, String> {
    let split = data.iter().position(|&b| b == 0xFF).unwrap_or(data.len());
    let (rgb_text, depth_text) = (text_of(&data[..split]), text_of(data.get(split + 1..).unwrap_or(&[])));
    let lists = [parse_image_list(&rgb_text, name), parse_image_list(&depth_text, name)];
    let [rgb, depth] = match lists {
        [Ok(a), Ok(b)] => [a, b],
        [Err(e), _] | [_, Err(e)] => return named(&e, name),
    };
    for e in rgb.iter().chain(&depth) {
        if !e.timestamp.is_finite() || e.file.is_empty() || e.file.chars().any(char::is_whitespace) {
            return Err(format!("accepted a bad list entry {e:?}"));
        }
    }
    let rgb_t: Vec<f64> = rgb.iter().map(|e| e.timestamp).collect();
    let depth_t: Vec<f64> = depth.iter().map(|e| e.timestamp).collect();
    let pairs = match tum::associate_lists(&rgb_t, &depth_t, name) {
        Ok(p) => p,
        Err(e) => return named(&e, name),
    };
    let (mut used_a, mut used_b) = (vec![false; rgb_t.len()], vec![false; depth_t.len()]);
    for &(i, j) in &pairs {
        let (Some(&a), Some(&b)) = (rgb_t.get(i), depth_t.get(j)) else {
            return Err(format!("pair ({i}, {j}) out of range"));
        };
        if std::mem::replace(&mut used_a[i], true) || std::mem::replace(&mut used_b[j], true) {
            return Err(format!("pair ({i}, {j}) reuses a frame"));
        }
        if (a - b).abs() >= tum::MAX_DEPTH_DT_S {
            return Err(format!("pair ({i}, {j}) is {} s apart", (a - b).abs()));
        }
    }
    if pairs.windows(2).any(|w| rgb_t[w[0].0] > rgb_t[w[1].0]) {
        return Err("pairs are not sorted by colour timestamp".into());
    }
    if rgb_t.len() * depth_t.len() <= 4096 {
        let mut want = greedy_reference(&rgb_t, &depth_t, tum::MAX_DEPTH_DT_S);
        let mut got = pairs;
        want.sort_unstable();
        got.sort_unstable();
        if got != want {
            return Err(format!("association {got:?} differs from the reference {want:?}"));
        }
    }
    Ok(Outcome::Accepted)
}

/// `associate.py`'s rule written the slow, obvious way: repeatedly take the closest pair of unused
/// timestamps (ties: smaller colour timestamp, smaller depth timestamp, then list order) while it
/// is closer than `max_dt`.
fn greedy_reference(a: &[f64], b: &[f64], max_dt: f64) -> Vec<(usize, usize)> {
    let (mut used_a, mut used_b) = (vec![false; a.len()], vec![false; b.len()]);
    let mut out = Vec::new();
    loop {
        let mut best: Option<(usize, usize)> = None;
        for i in (0..a.len()).filter(|&i| !used_a[i]) {
            for j in (0..b.len()).filter(|&j| !used_b[j]) {
                let d = (a[i] - b[j]).abs();
                if d.is_nan() || d >= max_dt {
                    continue;
                }
                let better = best.is_none_or(|(bi, bj)| {
                    let bd = (a[bi] - b[bj]).abs();
                    d.total_cmp(&bd)
                        .then(a[i].total_cmp(&a[bi]))
                        .then(b[j].total_cmp(&b[bj]))
                        .then(i.cmp(&bi))
                        .then(j.cmp(&bj))
                        .is_lt()
                });
                if better {
                    best = Some((i, j));
                }
            }
        }
        let Some((i, j)) = best else { return out };
        used_a[i] = true;
        used_b[j] = true;
        out.push((i, j));
    }
}

fn image(data: &[u8], name: &Path) -> Result<Outcome, String> {
    let in_limits = |w: u32, h: u32| w > 0 && h > 0 && w <= MAX_IMAGE_SIDE_PX && h <= MAX_IMAGE_SIDE_PX;
    let size = image_size_of(data, name);
    let header = size.as_ref().ok().copied();
    let by_size =
        judge(size, name, |(w, h)| if in_limits(w, h) { Ok(()) } else { Err(format!("size {w}x{h} accepted")) })?;
    let same_as_header = |w: u32, h: u32| match header {
        Some(s) if s != (w, h) => Err(format!("decoded {w}x{h} but the header says {}x{}", s.0, s.1)),
        _ => Ok(()),
    };
    let by_colour = judge(decode_colour(data, name), name, |img| {
        if !in_limits(img.width, img.height) || img.data.len() != img.width as usize * img.height as usize {
            return Err(format!("colour {}x{} with {} pixels", img.width, img.height, img.data.len()));
        }
        same_as_header(img.width, img.height)
    })?;
    let codec = DepthCodec { scale: 1000.0, max_is_invalid: true };
    let by_depth = judge(decode_depth(data, name, codec), name, |img| {
        if !in_limits(img.width, img.height) || img.data.len() != img.width as usize * img.height as usize {
            return Err(format!("depth {}x{} with {} values", img.width, img.height, img.data.len()));
        }
        if let Some(d) = img.data.iter().find(|d| !(d.is_finite() && **d >= 0.0 && **d <= 65.535)) {
            return Err(format!("depth value {d} m from 16-bit millimetres"));
        }
        same_as_header(img.width, img.height)
    })?;
    // A decodable image has a readable header; accepted means decoded as one kind or the other.
    if by_size == Outcome::Rejected && (by_colour, by_depth) != (Outcome::Rejected, Outcome::Rejected) {
        return Err("decoded an image whose header size was refused".into());
    }
    Ok(if by_colour == Outcome::Accepted || by_depth == Outcome::Accepted {
        Outcome::Accepted
    } else {
        Outcome::Rejected
    })
}

/// A fresh folder per call, unique across threads and processes.
fn scratch_dir() -> Result<PathBuf, String> {
    static CALLS: AtomicUsize = AtomicUsize::new(0);
    let n = CALLS.fetch_add(1, Ordering::Relaxed);
    let dir = std::env::temp_dir().join(format!("s3slam-fuzz-frame-{}-{n}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    Ok(dir)
}

fn frame(data: &[u8]) -> Result<Outcome, String> {
    let [sel, l0, l1, rest @ ..] = data else { return Ok(Outcome::Rejected) };
    let colour_len = (u16::from_le_bytes([*l0, *l1]) as usize).min(rest.len());
    let (colour, depth) = rest.split_at(colour_len);
    let dir = scratch_dir()?;
    let result = frame_in(&dir, *sel, colour, depth);
    let _ = std::fs::remove_dir_all(&dir);
    result
}

fn frame_in(dir: &Path, sel: u8, colour: &[u8], depth: &[u8]) -> Result<Outcome, String> {
    let write = |rel: &str, bytes: &[u8]| -> Result<(), String> {
        let p = dir.join(rel);
        if let Some(parent) = p.parent() {
            std::fs::create_dir_all(parent).map_err(|e| format!("{}: {e}", parent.display()))?;
        }
        std::fs::write(&p, bytes).map_err(|e| format!("{}: {e}", p.display()))
    };
    let identity = "1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n";
    let scannet = sel & 1 == 1;
    let opts = ReaderOptions { scannet_crop_px: u32::from(sel >> 1 & 7), ..ReaderOptions::default() };
    let format = if scannet {
        write("color/0.jpg", colour)?;
        write("depth/0.png", depth)?;
        write("pose/0.txt", identity.as_bytes())?;
        write("intrinsic/intrinsic_depth.txt", b"30 0 15.5 0\n0 30 11.5 0\n0 0 1 0\n0 0 0 1\n")?;
        DatasetFormat::Scannet
    } else {
        write("frame-000000.color.png", colour)?;
        write("frame-000000.depth.png", depth)?;
        write("frame-000000.pose.txt", identity.as_bytes())?;
        write("camera-intrinsics.txt", b"30 0 15.5\n0 30 11.5\n0 0 1\n")?;
        DatasetFormat::SevenScenes
    };
    let dir_name = dir.to_string_lossy().into_owned();
    let named_in_dir = |e: IoError| {
        let text = e.to_string();
        if text.contains(&dir_name) {
            Ok(Outcome::Rejected)
        } else {
            Err(format!("error does not name a file: {text}"))
        }
    };
    let ds = match open_dataset(dir, Some(format), &opts) {
        Ok(ds) => ds,
        Err(e) => return named_in_dir(e),
    };
    let camera = ds.camera();
    camera.validate().map_err(|e| format!("sequence camera {camera:?}: {e}"))?;
    match ds.frame(0) {
        Err(e) => named_in_dir(e),
        Ok(f) => {
            f.check_size(&camera)?;
            if let Some(d) = f.depth_m.iter().find(|d| !(d.is_finite() && **d >= 0.0)) {
                return Err(format!("depth value {d}"));
            }
            Ok(Outcome::Accepted)
        }
    }
}

/// Small valid inputs for `target`, in its input layout: the seed corpus of the fuzzer and the
/// starting points of the mutation property tests.
pub fn seeds(target: Target) -> Vec<Vec<u8>> {
    match target {
        Target::Ply => ply_seeds(),
        Target::Trajectory => trajectory_seeds(),
        Target::MatrixFiles => matrix_seeds(),
        Target::TumLists => vec![
            b"# colour images\n1.000 rgb/1.png\n1.033 rgb/2.png\n1.066 rgb/3.png\n\xFF# depth\n1.010 depth/1.png\n\
              1.040 depth/2.png\n2.0 depth/3.png\n"
                .to_vec(),
            b"0 a.png\xFF0.019 b.png\n0.01 c.png\n".to_vec(),
        ],
        Target::Image => image_seeds(),
        Target::Frame => frame_seeds(),
    }
}

fn sample_mesh() -> s3slam_math::TriMesh {
    s3slam_math::TriMesh {
        positions: vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.5], [0.0, 1.0, -0.25]],
        colors: vec![[255, 0, 0], [0, 255, 0], [0, 0, 255], [12, 34, 56]],
        faces: vec![[0, 1, 2], [0, 2, 3]],
    }
}

fn ply_seeds() -> Vec<Vec<u8>> {
    let name = Path::new(SOURCE_NAME);
    let mut mesh = sample_mesh();
    let mut out = Vec::new();
    out.extend(crate::encode_ply(&mesh, name).ok());
    mesh.colors.clear();
    out.extend(crate::encode_ply(&mesh, name).ok());
    out.push(
        b"ply\nformat ascii 1.0\ncomment quad, normals, float colours, an extra element\nelement vertex 4\n\
          property double x\nproperty double y\nproperty double z\nproperty float nx\n\
          property float red\nproperty float green\nproperty float blue\nproperty list uchar float uv\n\
          element face 1\nproperty uchar flags\nproperty list int uint vertex_index\n\
          element edge 1\nproperty int a\nproperty int b\nend_header\n\
          0 0 0 1 1 0 0 2 0.5 0.25\n1 0 0 1 0 1 0 0\n1 1 0.5 1 0 0 1 1 7\n0 1 -0.25 1 0.05 0.13 0.22 0\n\
          9 4 0 1 2 3\n0 1\n"
            .to_vec(),
    );
    let mut be = b"ply\nformat binary_big_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\n\
                   property float z\nelement face 1\nproperty list uchar ushort vertex_indices\nend_header\n"
        .to_vec();
    for v in [[0.0f32, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]] {
        for x in v {
            be.extend_from_slice(&x.to_be_bytes());
        }
    }
    be.push(3);
    for i in 0..3u16 {
        be.extend_from_slice(&i.to_be_bytes());
    }
    out.push(be);
    out
}

fn with_selector(sel: u8, text: &str) -> Vec<u8> {
    let mut v = vec![sel];
    v.extend_from_slice(text.as_bytes());
    v
}

fn trajectory_seeds() -> Vec<Vec<u8>> {
    let mut t = s3slam_math::Trajectory::default();
    for k in 0..4 {
        let xi = s3slam_math::Tangent6::from_fn(|i, _| ((k * 7 + i * 3) as f64 * 0.37).sin());
        t.push(1305031102.175 + k as f64 / 30.0, Se3::exp(&xi));
    }
    let id = "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1";
    let inf = ["-inf"; 16].join(" ");
    vec![
        with_selector(0, &format_tum(&t)),
        with_selector(1, "# c\n1.5,1,2,3,0,0,0.7071,0.7071 # trailing\n\n2 0 0 0 0 0 0 1\n"),
        with_selector(2 | 4 | 8, &format!("{id}\n{inf}\n1 0 0 0.5 0 1 0 -1 0 0 1 2 0 0 0 1\n")),
        with_selector(3, "1 0 0 0.5 0 1 0 -1 0 0 1 2\n1 0 0 0 0 1 0 0 0 0 1 0\n"),
    ]
}

fn matrix_seeds() -> Vec<Vec<u8>> {
    // 0.1 rad about z, printed to 7 digits as the datasets do.
    let pose = "9.950042e-01 -9.983342e-02 0.0 1.5\n9.983342e-02 9.950042e-01 0.0 -0.25\n0 0 1 2\n0 0 0 1\n";
    vec![
        with_selector(0, "1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n"),
        with_selector(0, pose),
        with_selector(1, &format!("{}\n", ["-inf"; 16].join(" "))),
        with_selector(1, pose),
        with_selector(2, "5.85e+02 0 3.2e+02\n0 5.85e+02 2.4e+02\n0 0 1\n"),
        with_selector(3, "30 0 19.5 0\n0 31 14.5 0\n0 0 1 0\n0 0 0 1\n"),
        with_selector(
            4,
            r#"{"camera": {"w": 64, "h": 48, "fx": 60.0, "fy": 60.0, "cx": 31.5, "cy": 23.5, "scale": 6553.5}}"#,
        ),
        with_selector(4, r#"{"camera": {"w": 1200, "h": 680, "fx": 600.0, "fy": 600.0, "cx": 599.5, "cy": 339.5}}"#),
    ]
}

/// PNG or JPEG bytes of a small image.
fn encode(img: image::DynamicImage, format: image::ImageFormat) -> Vec<u8> {
    let mut out = std::io::Cursor::new(Vec::new());
    // Encoding a small in-memory image cannot fail for these formats; a failure gives no seed.
    match img.write_to(&mut out, format) {
        Ok(()) => out.into_inner(),
        Err(_) => Vec::new(),
    }
}

fn rgb_image(w: u32, h: u32) -> image::DynamicImage {
    image::DynamicImage::ImageRgb8(image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([(x * 40) as u8, (y * 50) as u8, ((x + y) * 20) as u8])
    }))
}

fn depth_image(w: u32, h: u32) -> image::DynamicImage {
    image::DynamicImage::ImageLuma16(image::ImageBuffer::from_fn(w, h, |x, y| {
        image::Luma([if (x + y) % 5 == 0 { 0 } else { 500 + 100 * x as u16 + 7 * y as u16 }])
    }))
}

fn image_seeds() -> Vec<Vec<u8>> {
    use image::ImageFormat::{Jpeg, Png};
    let rgba16 = image::DynamicImage::ImageRgba16(image::ImageBuffer::from_fn(3, 2, |x, y| {
        image::Rgba([x as u16 * 9000, y as u16 * 20000, 7, 65535])
    }));
    let grey =
        image::DynamicImage::ImageLuma8(image::GrayImage::from_fn(4, 3, |x, y| image::Luma([(x * y * 20) as u8])));
    vec![
        encode(rgb_image(6, 4), Png),
        encode(rgb_image(8, 8), Jpeg),
        encode(depth_image(5, 3), Png),
        encode(rgba16, Png),
        encode(grey, Png),
    ]
}

fn frame_input(sel: u8, colour: &[u8], depth: &[u8]) -> Vec<u8> {
    let mut v = vec![sel];
    v.extend_from_slice(&(colour.len().min(u16::MAX as usize) as u16).to_le_bytes());
    v.extend_from_slice(colour);
    v.extend_from_slice(depth);
    v
}

fn frame_seeds() -> Vec<Vec<u8>> {
    use image::ImageFormat::{Jpeg, Png};
    let (w, h) = (32, 24);
    let depth = encode(depth_image(w, h), Png);
    vec![
        // 7-Scenes, same sizes.
        frame_input(0, &encode(rgb_image(w, h), Png), &depth),
        // ScanNet: a larger JPEG colour resized to the depth size, 2 px crop.
        frame_input(1 | 2 << 1, &encode(rgb_image(2 * w + 3, 2 * h + 1), Jpeg), &depth),
        // ScanNet: a smaller colour enlarged, no crop.
        frame_input(1, &encode(rgb_image(w / 2, h / 2), Png), &depth),
        // 7-Scenes with a size mismatch (an error, but a useful start).
        frame_input(0, &encode(rgb_image(w + 1, h), Png), &depth),
    ]
}
