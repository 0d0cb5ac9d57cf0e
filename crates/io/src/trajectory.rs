//! Trajectory files (docs/formats.md §Trajectory files): the TUM RGB-D format
//! ("timestamp tx ty tz qx qy qz qw", camera-to-world) read and written, and row-major matrix
//! lines read as inputs: 16 floats per line (Replica `traj.txt`, one 4×4 camera-to-world matrix
//! per frame) or 12 (a 3×4 matrix, KITTI layout). `read_trajectory_auto` tells them apart by the
//! number of columns.
//!
//! Text rules shared by all formats: `#` starts a comment, blank lines are skipped, values are
//! separated by whitespace or commas (as TUM's `associate.py` accepts). Errors name the file and
//! the 1-based line.

use crate::IoError;
use s3slam_math::{Se3, Trajectory};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// How far a TUM quaternion's norm may be from 1 before the line is rejected. Files written with
/// 4 to 6 decimals are off by 1e-4 at most; anything past 1 % is not a rotation that was meant.
pub const QUATERNION_NORM_TOLERANCE: f64 = 1e-2;

/// The text layouts a trajectory file can have.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TrajectoryFormat {
    /// TUM RGB-D: `timestamp tx ty tz qx qy qz qw` per line.
    Tum,
    /// 16 row-major floats per line: a 4×4 camera-to-world matrix (Replica `traj.txt`).
    Matrix4x4,
    /// 12 row-major floats per line: the top 3×4 block (KITTI odometry poses).
    Matrix3x4,
}

impl TrajectoryFormat {
    /// Number of values on every data line.
    pub fn columns(self) -> usize {
        match self {
            Self::Tum => 8,
            Self::Matrix4x4 => 16,
            Self::Matrix3x4 => 12,
        }
    }

    /// The format whose lines have `n` values, if any.
    pub fn from_columns(n: usize) -> Option<Self> {
        match n {
            8 => Some(Self::Tum),
            16 => Some(Self::Matrix4x4),
            12 => Some(Self::Matrix3x4),
            _ => None,
        }
    }
}

/// What to do with a pose line that holds infinite values.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum MissingPoses {
    /// Every non-finite value is an error (the default: a trajectory to evaluate must be whole).
    #[default]
    Reject,
    /// A line whose values include ±inf (and no NaN) is a pose the source did not have, as in
    /// ScanNet's `-inf` matrices: it is left out, and its line number is reported. It still takes
    /// its frame index, so the timestamps of the following matrix lines do not shift.
    Skip,
}

/// Options for [`read_trajectory`].
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct TrajectoryReadOptions {
    /// The layout, or `None` to detect it from the first data line.
    pub format: Option<TrajectoryFormat>,
    /// Frame rate for matrix files, which have no clock: line k (0-based, over data lines) gets the
    /// timestamp k / fps, or k itself when `None`. Ignored for TUM files.
    pub fps: Option<f64>,
    /// Handling of `±inf` pose lines.
    pub missing: MissingPoses,
}

/// A trajectory as read from a file, with what was left out of it.
#[derive(Clone, Debug, PartialEq)]
pub struct TrajectoryFile {
    /// The poses, in file order.
    pub trajectory: Trajectory,
    /// The layout that was read.
    pub format: TrajectoryFormat,
    /// 1-based line numbers of the pose lines skipped as missing (only with [`MissingPoses::Skip`]).
    pub missing_lines: Vec<usize>,
}

fn parse_err(path: &Path, line: usize, msg: impl Into<String>) -> IoError {
    IoError::Parse { path: path.to_path_buf(), line, msg: msg.into() }
}

fn pose_err(path: &Path, line: usize, msg: impl Into<String>) -> IoError {
    IoError::BadPose { path: path.to_path_buf(), line, msg: msg.into() }
}

/// The data lines of a trajectory text: (1-based line number, values as text).
fn data_lines(text: &str) -> impl Iterator<Item = (usize, Vec<&str>)> {
    text.lines().enumerate().filter_map(|(i, raw)| {
        let content = raw.split('#').next().unwrap_or("");
        let fields: Vec<&str> =
            content.split(|c: char| c.is_whitespace() || c == ',').filter(|s| !s.is_empty()).collect();
        (!fields.is_empty()).then_some((i + 1, fields))
    })
}

/// Parses one value; Rust's float parser accepts `inf`/`-inf`/`nan`, which the callers then judge.
fn parse_value(path: &Path, line: usize, column: usize, s: &str) -> Result<f64, IoError> {
    s.parse::<f64>().map_err(|_| parse_err(path, line, format!("column {column}: '{s}' is not a number")))
}

/// Reads a trajectory file with explicit options (format detection, fps, missing-pose policy).
pub fn read_trajectory(path: &Path, opts: &TrajectoryReadOptions) -> Result<TrajectoryFile, IoError> {
    let text = std::fs::read_to_string(path).map_err(|e| IoError::os(path, e))?;
    parse_trajectory(&text, path, opts)
}

/// Parses trajectory text; `path` is only used to name the source in errors.
pub fn parse_trajectory(text: &str, path: &Path, opts: &TrajectoryReadOptions) -> Result<TrajectoryFile, IoError> {
    if let Some(fps) = opts.fps.filter(|f| !(f.is_finite() && *f > 0.0)) {
        return Err(parse_err(path, 0, format!("frame rate must be positive and finite, got {fps}")));
    }
    let mut format = opts.format;
    let mut trajectory = Trajectory::default();
    let mut missing_lines = Vec::new();
    for (frame_index, (line, fields)) in data_lines(text).enumerate() {
        let fmt = match format {
            Some(f) => f,
            None => {
                let f = TrajectoryFormat::from_columns(fields.len()).ok_or_else(|| {
                    parse_err(
                        path,
                        line,
                        format!(
                            "{} values: not a known trajectory layout (8 = TUM 'timestamp tx ty tz qx qy qz qw', \
                             16 = row-major 4x4 matrix, 12 = row-major 3x4 matrix)",
                            fields.len()
                        ),
                    )
                })?;
                format = Some(f);
                f
            }
        };
        if fields.len() != fmt.columns() {
            return Err(parse_err(
                path,
                line,
                format!("{} values where the {:?} layout of this file has {}", fields.len(), fmt, fmt.columns()),
            ));
        }
        let values = fields
            .iter()
            .enumerate()
            .map(|(c, s)| parse_value(path, line, c + 1, s))
            .collect::<Result<Vec<f64>, IoError>>()?;
        if values.iter().any(|v| v.is_nan()) {
            return Err(pose_err(path, line, "NaN value"));
        }
        if values.iter().any(|v| v.is_infinite()) {
            match opts.missing {
                MissingPoses::Skip => {
                    missing_lines.push(line);
                    continue;
                }
                MissingPoses::Reject => return Err(pose_err(path, line, "infinite value (a missing pose?)")),
            }
        }
        let (timestamp, pose) = match fmt {
            TrajectoryFormat::Tum => (values[0], tum_pose(path, line, &values[1..])?),
            TrajectoryFormat::Matrix4x4 | TrajectoryFormat::Matrix3x4 => {
                let mut m = [0.0; 16];
                m[..values.len()].copy_from_slice(&values);
                if fmt == TrajectoryFormat::Matrix3x4 {
                    m[15] = 1.0;
                }
                let pose = Se3::from_row_major(&m).map_err(|e| pose_err(path, line, e.to_string()))?;
                let t = frame_index as f64;
                (opts.fps.map_or(t, |fps| t / fps), pose)
            }
        };
        trajectory.push(timestamp, pose);
    }
    if trajectory.is_empty() {
        let what = if missing_lines.is_empty() {
            "no pose lines (only comments or blank lines)".to_string()
        } else {
            format!("all {} pose lines are missing (infinite)", missing_lines.len())
        };
        return Err(IoError::Empty { path: path.to_path_buf(), what });
    }
    Ok(TrajectoryFile { trajectory, format: format.unwrap_or(TrajectoryFormat::Tum), missing_lines })
}

/// `tx ty tz qx qy qz qw` to a pose, rejecting quaternions that are not (close to) unit length.
fn tum_pose(path: &Path, line: usize, v: &[f64]) -> Result<Se3, IoError> {
    let q = [v[3], v[4], v[5], v[6]];
    let norm = q.iter().map(|x| x * x).sum::<f64>().sqrt();
    if (norm - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
        return Err(pose_err(
            path,
            line,
            format!("quaternion (qx qy qz qw) = ({} {} {} {}) has norm {norm:.6}, not 1", q[0], q[1], q[2], q[3]),
        ));
    }
    Se3::from_tum([v[0], v[1], v[2]], q).map_err(|e| pose_err(path, line, e.to_string()))
}

/// Reads a TUM-format file (`timestamp tx ty tz qx qy qz qw`), strictly.
pub fn read_tum(path: &Path) -> Result<Trajectory, IoError> {
    let opts = TrajectoryReadOptions { format: Some(TrajectoryFormat::Tum), ..Default::default() };
    Ok(read_trajectory(path, &opts)?.trajectory)
}

/// Reads a Replica `traj.txt` (16 floats per line, row-major camera-to-world); line k gets the
/// timestamp k / fps, or k when `fps` is `None`.
pub fn read_replica_traj(path: &Path, fps: Option<f64>) -> Result<Trajectory, IoError> {
    let opts = TrajectoryReadOptions { format: Some(TrajectoryFormat::Matrix4x4), fps, ..Default::default() };
    Ok(read_trajectory(path, &opts)?.trajectory)
}

/// Reads TUM, 4×4-matrix or 3×4-matrix lines, detected from the number of values on the first
/// data line. Matrix lines get their index as timestamp. Non-finite values are errors.
pub fn read_trajectory_auto(path: &Path) -> Result<Trajectory, IoError> {
    Ok(read_trajectory(path, &TrajectoryReadOptions::default())?.trajectory)
}

/// The TUM text of a trajectory, with a header comment. Every value is written in Rust's shortest
/// round-trip form, so reading the text back gives the same f64 bits (no digits are lost).
pub fn format_tum(trajectory: &Trajectory) -> String {
    let mut out = String::with_capacity(64 + trajectory.len() * 120);
    out.push_str("# timestamp tx ty tz qx qy qz qw\n");
    for p in &trajectory.poses {
        let (t, q) = p.world_from_cam.to_tum();
        // Writing to a String cannot fail.
        let _ = writeln!(out, "{} {} {} {} {} {} {} {}", p.timestamp, t[0], t[1], t[2], q[0], q[1], q[2], q[3]);
    }
    out
}

/// Writes a trajectory in TUM format. Non-finite poses or timestamps are refused, so that every
/// file written can be read back.
pub fn write_tum(path: &Path, trajectory: &Trajectory) -> Result<(), IoError> {
    if let Some((i, _)) =
        trajectory.poses.iter().enumerate().find(|(_, p)| !p.timestamp.is_finite() || !p.world_from_cam.is_finite())
    {
        return Err(pose_err(path, i + 2, format!("refusing to write pose {i}: non-finite timestamp or pose")));
    }
    std::fs::write(path, format_tum(trajectory)).map_err(|e| IoError::os(path, e))
}

/// A path for error messages of in-memory text.
pub fn memory_path(name: &str) -> PathBuf {
    PathBuf::from(format!("<{name}>"))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use s3slam_math::{Tangent6, Vec3};

    fn p() -> PathBuf {
        memory_path("test")
    }

    fn parse(text: &str) -> Result<TrajectoryFile, IoError> {
        parse_trajectory(text, &p(), &TrajectoryReadOptions::default())
    }

    #[test]
    fn reads_tum_with_comments_blanks_and_commas() {
        let text = "# ground truth\n\n1.5 1 2 3 0 0 0 1\n  # indented comment\n2.0,0,0,0, 0,0,0.7071067811865476,0.7071067811865476 # trailing\n";
        let f = parse(text).unwrap();
        assert_eq!(f.format, TrajectoryFormat::Tum);
        let t = &f.trajectory;
        assert_eq!(t.timestamps(), vec![1.5, 2.0]);
        assert_eq!(t.poses[0].world_from_cam.translation, Vec3::new(1.0, 2.0, 3.0));
        // 90° about z: x axis maps to y.
        let r = t.poses[1].world_from_cam.rotation.rotate(&Vec3::x());
        assert!((r - Vec3::y()).norm() < 1e-12);
    }

    #[test]
    fn tum_round_trip_is_bit_exact() {
        let mut t = Trajectory::default();
        for k in 0..20 {
            let xi = Tangent6::from_fn(|i, _| ((k * 7 + i * 3) as f64 * 0.37).sin() * if i < 3 { 3.0 } else { 1.0 });
            t.push(1305031102.175304 + k as f64 / 30.0, Se3::exp(&xi));
        }
        let back = parse(&format_tum(&t)).unwrap().trajectory;
        assert_eq!(back.timestamps(), t.timestamps());
        for (a, b) in back.poses.iter().zip(&t.poses) {
            assert_eq!(a.world_from_cam.translation, b.world_from_cam.translation);
            // The quaternion is exact text; its matrix agrees to f64 rounding.
            assert!((a.world_from_cam.to_matrix4() - b.world_from_cam.to_matrix4()).abs().max() < 1e-15);
        }
        let dir = std::env::temp_dir().join(format!("s3slam-io-traj-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("t.txt");
        write_tum(&file, &t).unwrap();
        assert_eq!(read_tum(&file).unwrap().timestamps(), t.timestamps());
        assert_eq!(read_trajectory_auto(&file).unwrap().len(), 20);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn reads_matrix_lines_with_index_or_fps_timestamps() {
        let id = "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1";
        let moved = "1 0 0 0.5 0 1 0 -1 0 0 1 2 0 0 0 1";
        let text = format!("{id}\n{moved}\n{id}\n");
        let f = parse(&text).unwrap();
        assert_eq!(f.format, TrajectoryFormat::Matrix4x4);
        assert_eq!(f.trajectory.timestamps(), vec![0.0, 1.0, 2.0]);
        assert_eq!(f.trajectory.poses[1].world_from_cam.translation, Vec3::new(0.5, -1.0, 2.0));
        let opts = TrajectoryReadOptions { fps: Some(30.0), ..Default::default() };
        let g = parse_trajectory(&text, &p(), &opts).unwrap();
        assert_eq!(g.trajectory.timestamps(), vec![0.0, 1.0 / 30.0, 2.0 / 30.0]);
        let kitti = "1 0 0 0.5 0 1 0 -1 0 0 1 2\n";
        let k = parse(kitti).unwrap();
        assert_eq!(k.format, TrajectoryFormat::Matrix3x4);
        assert_eq!(k.trajectory.poses[0].world_from_cam.translation, Vec3::new(0.5, -1.0, 2.0));
    }

    #[test]
    fn reads_the_replica_office0_trajectory() {
        let path = crate::testdata::shared_data_dir().unwrap().join("replica-office0/office0/traj.txt");
        let t = read_replica_traj(&path, None).unwrap();
        assert_eq!(t.len(), 2000);
        assert_eq!(t.poses[1999].timestamp, 1999.0);
        assert_eq!(read_trajectory_auto(&path).unwrap(), t);
    }

    #[test]
    fn missing_poses_are_skipped_only_when_asked() {
        let inf = "-inf -inf -inf -inf -inf -inf -inf -inf -inf -inf -inf -inf -inf -inf -inf -inf";
        let id = "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1";
        let text = format!("{id}\n{inf}\n{id}\n");
        let err = parse(&text).unwrap_err();
        assert!(matches!(err, IoError::BadPose { line: 2, .. }), "{err}");
        let opts = TrajectoryReadOptions { missing: MissingPoses::Skip, ..Default::default() };
        let f = parse_trajectory(&text, &p(), &opts).unwrap();
        assert_eq!(f.missing_lines, vec![2]);
        // The frame after the gap keeps its index as timestamp.
        assert_eq!(f.trajectory.timestamps(), vec![0.0, 2.0]);
        // NaN is never a missing pose.
        let nan = format!("{id}\n{}\n", id.replacen('1', "nan", 1));
        assert!(matches!(parse_trajectory(&nan, &p(), &opts), Err(IoError::BadPose { line: 2, .. })));
        // All missing: empty.
        assert!(matches!(parse_trajectory(&format!("{inf}\n"), &p(), &opts), Err(IoError::Empty { .. })));
    }

    #[test]
    fn bad_input_names_the_line() {
        let cases: [(&str, usize); 7] = [
            ("1 0 0 0 0 0 0 1\n1 0 0 x 0 0 0 1\n", 2),    // unparsable value
            ("# c\n1 0 0 0 0 0 0 1\n2 0 0 0 0 0 1\n", 3), // too few columns
            ("1 2 3\n", 1),                               // unknown layout
            ("1 0 0 0 0 0 0 0\n", 1),                     // zero quaternion
            ("1 0 0 0 0 0 0 2\n", 1),                     // non-unit quaternion
            ("1 0 0 inf 0 0 0 1\n", 1),                   // infinite
            ("1 0 0 0 0 0 0 1 0 0 0 0 0 0 0 1\n", 1),     // 16 values but not a rigid matrix
        ];
        for (text, line) in cases {
            let err = parse(text).unwrap_err();
            let got = match &err {
                IoError::Parse { line, .. } | IoError::BadPose { line, .. } => *line,
                other => panic!("unexpected {other}"),
            };
            assert_eq!(got, line, "{text:?}: {err}");
            assert!(err.to_string().starts_with("<test>:"), "{err}");
        }
        assert!(matches!(parse("# only a comment\n\n"), Err(IoError::Empty { .. })));
        assert!(matches!(parse(""), Err(IoError::Empty { .. })));
        // Slightly denormalised quaternions (few decimals) are accepted and normalised.
        let f = parse("0 0 0 0 0 0 0.7071 0.7071\n").unwrap();
        assert!((f.trajectory.poses[0].world_from_cam.rotation.matrix().determinant() - 1.0).abs() < 1e-12);
        let missing = read_tum(Path::new("/nonexistent/traj.txt")).unwrap_err();
        assert!(matches!(missing, IoError::Os { .. }) && missing.to_string().contains("/nonexistent/traj.txt"));
        let opts = TrajectoryReadOptions { fps: Some(0.0), ..Default::default() };
        assert!(parse_trajectory("1 0 0 0 0 0 0 1\n", &p(), &opts).is_err());
    }

    #[test]
    fn write_refuses_non_finite() {
        let mut t = Trajectory::default();
        t.push(f64::NAN, Se3::identity());
        let file = std::env::temp_dir().join(format!("s3slam-io-bad-{}.txt", std::process::id()));
        assert!(matches!(write_tum(&file, &t), Err(IoError::BadPose { .. })));
        assert!(!file.exists());
    }
}
