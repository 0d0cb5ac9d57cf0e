//! What a run tells the outside while it runs (docs/formats.md §Run folder): the `log.txt` writer
//! (also forwarded to `tracing`), and the observer the CLI draws its progress bar from and a live
//! viewer its frames, poses and meshes.

use crate::SlamError;
use crate::slam::Slam;
use crate::tracker::FrameFlag;
use s3slam_io::Frame;
use s3slam_math::{PinholeCamera, Se3, TriMesh};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Per-frame progress handed to the observer (the CLI's progress bar).
#[derive(Clone, Debug, PartialEq)]
pub struct FrameProgress {
    /// Index of the frame in the stream.
    pub frame_index: usize,
    /// Frames processed so far, this one included.
    pub processed: usize,
    /// Frames the run will process.
    pub total: usize,
    /// Keyframes so far.
    pub keyframes: usize,
    /// Best tracking loss of this frame (`None` when not tracked).
    pub tracking_loss: Option<f64>,
    /// Wall time spent on this frame, seconds.
    pub frame_time_s: f64,
    /// Whether the frame became a keyframe.
    pub is_keyframe: bool,
    /// Flags raised for this frame.
    pub flags: Vec<FrameFlag>,
}

/// Receives progress during [`crate::run`]; every method has an empty default.
pub trait RunObserver {
    /// Called once the run knows how many frames it will process.
    fn on_start(&mut self, _total_frames: usize) {}
    /// Called after each processed frame.
    fn on_frame(&mut self, _progress: &FrameProgress) {}
    /// Called for each line written to `log.txt`.
    fn on_log(&mut self, _line: &str) {}
    /// Called after each processed frame with its images and estimated pose (borrowed, free).
    fn on_frame_data(&mut self, _data: &FrameData<'_>) {}
    /// Every how many processed frames this observer wants a [`LiveView`] (asked once at the
    /// start); `None` (the default): only the final one.
    fn live_every_frames(&self) -> Option<usize> {
        None
    }
    /// Called every [`Self::live_every_frames`] frames when asked for, and once at the end (with
    /// the final mesh).
    fn on_live(&mut self, _view: &LiveView<'_>) {}
    /// Asked before each frame: true stops the run there, as Ctrl-C does. The run then writes
    /// its folder with everything needed to resume (`metrics.json` says `interrupted`).
    fn should_stop(&mut self) -> bool {
        false
    }
}

/// One processed frame as a live viewer sees it, borrowed from the pipeline.
#[derive(Clone, Copy, Debug)]
pub struct FrameData<'a> {
    /// The input frame: index, timestamp, colour, metric depth, ground-truth pose if any.
    pub frame: &'a Frame,
    /// The intrinsics of the input frames.
    pub camera: &'a PinholeCamera,
    /// The pose estimated for this frame (later HBA refinements come with [`LiveView::trajectory`]).
    pub world_from_cam: Se3,
    /// Whether the frame became a keyframe.
    pub is_keyframe: bool,
}

/// The map as it stands after a frame: a read-only handle on the step core, from which an
/// observer meshes ([`Slam::mesh`]), renders ([`Slam::render`]) and reads poses
/// ([`Slam::trajectory`], [`Slam::keyframes`]) itself, at the cost it chooses.
#[derive(Clone, Copy)]
pub struct LiveView<'a> {
    /// The newest processed frame.
    pub frame_index: usize,
    /// The SLAM system.
    pub slam: &'a Slam,
    /// The run's final mesh, in the last view.
    pub final_mesh: Option<&'a TriMesh>,
    /// True for the last view, sent after the final mesh.
    pub is_final: bool,
}

/// Two observers as one (the CLI's progress bar and a viewer); the first one's live interval wins.
pub struct TeeObserver<'a>(pub &'a mut dyn RunObserver, pub &'a mut dyn RunObserver);

impl RunObserver for TeeObserver<'_> {
    fn on_start(&mut self, total_frames: usize) {
        self.0.on_start(total_frames);
        self.1.on_start(total_frames);
    }
    fn on_frame(&mut self, progress: &FrameProgress) {
        self.0.on_frame(progress);
        self.1.on_frame(progress);
    }
    fn on_log(&mut self, line: &str) {
        self.0.on_log(line);
        self.1.on_log(line);
    }
    fn on_frame_data(&mut self, data: &FrameData<'_>) {
        self.0.on_frame_data(data);
        self.1.on_frame_data(data);
    }
    fn live_every_frames(&self) -> Option<usize> {
        self.0.live_every_frames().or_else(|| self.1.live_every_frames())
    }
    fn on_live(&mut self, view: &LiveView<'_>) {
        self.0.on_live(view);
        self.1.on_live(view);
    }
    fn should_stop(&mut self) -> bool {
        // Both are asked (no short cut), so each sees every poll.
        let a = self.0.should_stop();
        let b = self.1.should_stop();
        a || b
    }
}

/// An observer that ignores everything.
#[derive(Clone, Copy, Debug, Default)]
pub struct NullObserver;

impl RunObserver for NullObserver {}

/// `log.txt`: one line per event, with seconds since the start of the run.
pub struct RunLog {
    path: PathBuf,
    file: std::io::BufWriter<std::fs::File>,
    start: Instant,
}

impl RunLog {
    /// Creates (truncates) `path`.
    pub fn create(path: &Path) -> Result<Self, SlamError> {
        let file = std::fs::File::create(path).map_err(|e| SlamError::os(path, e))?;
        Ok(Self { path: path.to_path_buf(), file: std::io::BufWriter::new(file), start: Instant::now() })
    }

    /// Opens `path` for appending (a resumed run continues its log).
    pub fn append(path: &Path) -> Result<Self, SlamError> {
        let file =
            std::fs::OpenOptions::new().create(true).append(true).open(path).map_err(|e| SlamError::os(path, e))?;
        Ok(Self { path: path.to_path_buf(), file: std::io::BufWriter::new(file), start: Instant::now() })
    }

    /// Writes an INFO line (also a `tracing` debug event: the CLI's bar carries the progress).
    pub fn info(&mut self, hooks: &mut dyn RunObserver, msg: &str) -> Result<(), SlamError> {
        tracing::debug!("{msg}");
        self.line(hooks, "INFO", msg)
    }

    /// Writes a WARN line (also a `tracing` warning).
    pub fn warn(&mut self, hooks: &mut dyn RunObserver, msg: &str) -> Result<(), SlamError> {
        tracing::warn!("{msg}");
        self.line(hooks, "WARN", msg)
    }

    fn line(&mut self, hooks: &mut dyn RunObserver, level: &str, msg: &str) -> Result<(), SlamError> {
        let line = format!("[{:10.3}s] {level} {msg}", self.start.elapsed().as_secs_f64());
        hooks.on_log(&line);
        // Flushed per line: a long run's log must be readable while it runs (and after a crash).
        writeln!(self.file, "{line}").and_then(|()| self.file.flush()).map_err(|e| SlamError::os(&self.path, e))
    }

    /// Flushes the file.
    pub fn flush(&mut self) -> Result<(), SlamError> {
        self.file.flush().map_err(|e| SlamError::os(&self.path, e))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Default)]
    struct Count {
        starts: usize,
        frames: usize,
        logs: usize,
        lives: usize,
        every: Option<usize>,
    }

    impl RunObserver for Count {
        fn on_start(&mut self, _: usize) {
            self.starts += 1;
        }
        fn on_frame(&mut self, _: &FrameProgress) {
            self.frames += 1;
        }
        fn on_log(&mut self, _: &str) {
            self.logs += 1;
        }
        fn live_every_frames(&self) -> Option<usize> {
            self.every
        }
        fn on_live(&mut self, _: &LiveView<'_>) {
            self.lives += 1;
        }
    }

    #[test]
    fn tee_forwards_every_call_to_both_and_takes_the_first_live_interval() {
        let (mut a, mut b) = (Count::default(), Count { every: Some(3), ..Count::default() });
        let mut tee = TeeObserver(&mut a, &mut b);
        assert_eq!(tee.live_every_frames(), Some(3));
        tee.on_start(2);
        let progress = FrameProgress {
            frame_index: 0,
            processed: 1,
            total: 2,
            keyframes: 1,
            tracking_loss: None,
            frame_time_s: 0.1,
            is_keyframe: true,
            flags: Vec::new(),
        };
        tee.on_frame(&progress);
        tee.on_log("x");
        let cam = PinholeCamera::new(8, 6, 5.0, 5.0, 3.5, 2.5).unwrap();
        let slam = Slam::new(crate::SlamConfig::default(), cam).unwrap();
        tee.on_live(&LiveView { frame_index: 0, slam: &slam, final_mesh: None, is_final: true });
        for c in [&a, &b] {
            assert_eq!((c.starts, c.frames, c.logs, c.lives), (1, 1, 1, 1));
        }
        a.every = Some(5);
        assert_eq!(TeeObserver(&mut a, &mut b).live_every_frames(), Some(5));
        assert_eq!(TeeObserver(&mut NullObserver, &mut NullObserver).live_every_frames(), None);
    }
}
