//! Trajectory files (owned by the eval helper; placeholder until it lands).
