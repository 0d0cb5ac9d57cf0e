//! Background frame decoding: a [`Prefetcher`] decodes frames ahead of the consumer
//! on one thread, through a bounded channel, so PNG/JPEG decoding overlaps tracking and mapping.
//! Frames and errors arrive in request order.

use crate::{Dataset, Frame, IoError};
use std::sync::Arc;
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::thread::JoinHandle;

/// Default number of decoded frames held ahead of the consumer.
pub const DEFAULT_PREFETCH_DEPTH: usize = 4;

/// Decodes `indices` in order and sends each result; stops when the consumer hangs up.
fn produce(dataset: &dyn Dataset, indices: &[usize], tx: SyncSender<Result<Frame, IoError>>) {
    for &i in indices {
        if tx.send(dataset.frame(i)).is_err() {
            return;
        }
    }
}

/// The consuming end: yields exactly one item per requested index, or an error if the producer died.
struct Receiving {
    rx: Receiver<Result<Frame, IoError>>,
    remaining: usize,
}

impl Receiving {
    fn next(&mut self) -> Option<Result<Frame, IoError>> {
        if self.remaining == 0 {
            return None;
        }
        match self.rx.recv() {
            Ok(item) => {
                self.remaining -= 1;
                Some(item)
            }
            Err(_) => {
                let missing = self.remaining;
                self.remaining = 0;
                Some(Err(IoError::Decoder {
                    msg: format!("stopped with {missing} frames still to deliver (it panicked)"),
                }))
            }
        }
    }
}

/// Frames of a dataset decoded ahead on a background thread, delivered in order as an iterator of
/// `Result<Frame, IoError>`. At most `depth` decoded frames wait in the channel (plus the one the
/// thread is decoding). Dropping it stops the thread.
pub struct Prefetcher {
    receiving: Option<Receiving>,
    worker: Option<JoinHandle<()>>,
}

impl Prefetcher {
    /// Starts decoding `indices` of `dataset` in that order. `depth` is clamped to at least 1.
    pub fn new(dataset: Arc<dyn Dataset>, indices: Vec<usize>, depth: usize) -> Result<Self, IoError> {
        let (tx, rx) = sync_channel(depth.max(1));
        let remaining = indices.len();
        let worker = std::thread::Builder::new()
            .name("s3slam-prefetch".into())
            .spawn(move || produce(dataset.as_ref(), &indices, tx))
            .map_err(|e| IoError::Decoder { msg: format!("cannot start the thread: {e}") })?;
        Ok(Self { receiving: Some(Receiving { rx, remaining }), worker: Some(worker) })
    }

    /// Every frame of `dataset`, in order.
    pub fn all(dataset: Arc<dyn Dataset>, depth: usize) -> Result<Self, IoError> {
        let indices = (0..dataset.len()).collect();
        Self::new(dataset, indices, depth)
    }
}

impl Iterator for Prefetcher {
    type Item = Result<Frame, IoError>;
    fn next(&mut self) -> Option<Self::Item> {
        self.receiving.as_mut()?.next()
    }
}

impl Drop for Prefetcher {
    fn drop(&mut self) {
        // Hang up first so a thread blocked on a full channel wakes and exits.
        drop(self.receiving.take());
        if let Some(worker) = self.worker.take() {
            let _ = worker.join();
        }
    }
}

/// Prefetching over a borrowed dataset: runs `consume` with an iterator over `indices` that a scoped
/// background thread decodes ahead (same ordering and error rules as [`Prefetcher`]).
pub fn with_prefetch<R>(
    dataset: &dyn Dataset,
    indices: &[usize],
    depth: usize,
    consume: impl FnOnce(&mut dyn Iterator<Item = Result<Frame, IoError>>) -> R,
) -> Result<R, IoError> {
    std::thread::scope(|scope| {
        let (tx, rx) = sync_channel(depth.max(1));
        let worker = std::thread::Builder::new()
            .name("s3slam-prefetch".into())
            .spawn_scoped(scope, move || produce(dataset, indices, tx))
            .map_err(|e| IoError::Decoder { msg: format!("cannot start the thread: {e}") })?;
        let mut receiving = Receiving { rx, remaining: indices.len() };
        let mut iter = std::iter::from_fn(move || receiving.next());
        let out = consume(&mut iter);
        // Dropping the receiver (with `iter`) lets the producer exit if `consume` stopped early.
        drop(iter);
        // Joined by hand: a panic in the producer was already reported as an error item, and an
        // unjoined panicked thread would make `scope` panic.
        let _ = worker.join();
        Ok(out)
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use s3slam_math::PinholeCamera;
    use std::sync::atomic::{AtomicUsize, Ordering};

    /// Frames whose content encodes their index; odd indices in `bad` fail; panics at `panic_at`.
    struct Synthetic {
        len: usize,
        bad: Vec<usize>,
        panic_at: Option<usize>,
        decoded: AtomicUsize,
    }

    impl Dataset for Synthetic {
        fn name(&self) -> String {
            "synthetic".into()
        }
        fn len(&self) -> usize {
            self.len
        }
        fn camera(&self) -> PinholeCamera {
            PinholeCamera::new(2, 1, 1.0, 1.0, 0.5, 0.0).unwrap()
        }
        fn frame(&self, index: usize) -> Result<Frame, IoError> {
            self.decoded.fetch_add(1, Ordering::SeqCst);
            if Some(index) == self.panic_at {
                panic!("test panic in frame {index}");
            }
            if self.bad.contains(&index) {
                return Err(IoError::FrameOutOfRange { index, len: 0 });
            }
            std::thread::sleep(std::time::Duration::from_micros(200 * (index as u64 % 3)));
            Ok(Frame {
                index,
                timestamp: index as f64,
                width: 2,
                height: 1,
                rgb: vec![[index as u8; 3]; 2],
                depth_m: vec![index as f32; 2],
                world_from_cam_gt: None,
            })
        }
    }

    fn synthetic(len: usize, bad: Vec<usize>, panic_at: Option<usize>) -> Arc<Synthetic> {
        Arc::new(Synthetic { len, bad, panic_at, decoded: AtomicUsize::new(0) })
    }

    fn index_of(r: &Result<Frame, IoError>) -> usize {
        match r {
            Ok(f) => f.index,
            Err(IoError::FrameOutOfRange { index, .. }) => *index,
            Err(e) => panic!("unexpected {e}"),
        }
    }

    #[test]
    fn delivers_frames_and_errors_in_order() {
        let ds = synthetic(20, vec![3, 11], None);
        let order: Vec<usize> = vec![5, 3, 0, 19, 11, 7, 7, 2];
        for depth in [0, 1, 4, 50] {
            let got: Vec<Result<Frame, IoError>> = Prefetcher::new(ds.clone(), order.clone(), depth).unwrap().collect();
            assert_eq!(got.iter().map(index_of).collect::<Vec<_>>(), order);
            assert!(got[1].is_err() && got[4].is_err() && got.iter().filter(|r| r.is_err()).count() == 2);
            assert_eq!(got[3].as_ref().unwrap().depth_m[0], 19.0);
        }
        let all: Vec<usize> = Prefetcher::all(ds.clone(), 2).unwrap().map(|r| index_of(&r)).collect();
        assert_eq!(all, (0..20).collect::<Vec<_>>());
    }

    #[test]
    fn scoped_prefetch_matches_sequential_and_stops_early() {
        let ds = synthetic(30, vec![4], None);
        let indices: Vec<usize> = (0..30).collect();
        let seq: Vec<Result<Frame, IoError>> = indices.iter().map(|&i| ds.frame(i)).collect();
        let pre = with_prefetch(ds.as_ref(), &indices, 3, |it| it.collect::<Vec<_>>()).unwrap();
        assert_eq!(pre.len(), seq.len());
        for (a, b) in pre.iter().zip(&seq) {
            assert_eq!(a.as_ref().ok(), b.as_ref().ok());
            assert_eq!(index_of(a), index_of(b));
        }
        // Taking 2 of 30 returns promptly; the producer decodes at most 2 + depth + 1 frames.
        let ds = synthetic(30, vec![], None);
        let first = with_prefetch(ds.as_ref(), &indices, 3, |it| it.take(2).count()).unwrap();
        assert_eq!(first, 2);
        assert!(ds.decoded.load(Ordering::SeqCst) <= 6, "{}", ds.decoded.load(Ordering::SeqCst));
    }

    #[test]
    fn dropping_early_stops_the_thread_and_bounds_the_lookahead() {
        let ds = synthetic(1000, vec![], None);
        let mut p = Prefetcher::all(ds.clone(), 2).unwrap();
        assert_eq!(p.next().map(|r| index_of(&r)), Some(0));
        std::thread::sleep(std::time::Duration::from_millis(50));
        // 1 consumed + 2 queued + 1 blocked in send.
        assert!(ds.decoded.load(Ordering::SeqCst) <= 4, "{}", ds.decoded.load(Ordering::SeqCst));
        drop(p);
        assert!(ds.decoded.load(Ordering::SeqCst) <= 5);
    }

    #[test]
    fn a_panicking_decoder_becomes_an_error_not_a_short_stream() {
        let ds = synthetic(10, vec![], Some(4));
        let got: Vec<Result<Frame, IoError>> = Prefetcher::all(ds, 2).unwrap().collect();
        assert_eq!(got.len(), 5);
        assert!(got[..4].iter().all(|r| r.is_ok()));
        assert!(matches!(&got[4], Err(IoError::Decoder { msg }) if msg.contains("6 frames")), "{:?}", got[4]);
    }
}
