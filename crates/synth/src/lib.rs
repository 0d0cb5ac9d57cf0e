//! Synthetic RGB-D data (ARCHITECTURE.md; docs/formats.md §Dataset layouts): a procedural furnished room and
//! a multi-room floor with their camera paths, a Kinect-like depth-noise model, a ray-cast `Dataset`, and writers for the
//! Replica, TUM and 7-Scenes layouts, so the demo, the tests and the benchmarks need no data.

pub mod error;
pub mod floor;
pub mod from_mesh;
pub mod noise;
pub mod scene;
pub mod sequence;
pub mod trajectory;
pub mod writer;

pub use error::SynthError;
pub use floor::{
    FLOOR_LOOP_FRAMES, FloorRoom, TWIN_ROOMS, floor_pose, floor_rooms, floor_trajectory, procedural_floor,
};
pub use from_mesh::{
    DEFAULT_NUM_FRAMES, GT_MESH_FILE, ProceduralScene, SynthOptions, load_trajectory, synth_from_mesh,
};
pub use noise::{DepthNoise, Quantisation};
pub use scene::procedural_room;
pub use sequence::{MotionBlur, SyntheticSequence};
pub use trajectory::{
    FPS, RotationSweep, camera_preset, default_camera, default_pose, default_trajectory, look_rotation,
};
pub use writer::{Layout, WriteOptions, WriteSummary, write_sequence, write_sequence_with_progress};
