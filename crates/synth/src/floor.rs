//! The large-scene benchmark scene: a procedural office floor of eight furnished rooms on both sides
//! of a corridor (30.4 × 15.2 × 3 m), and a 2000-frame walk through every room that comes back to its
//! start, so the path closes a loop (docs/guide/synth.md §Built-in scenes).
//!
//! World frame as the room's: z up, floor at z = 0; the floor spans x ∈ [0, 30.4], y ∈ [0, 15.2].
//! South rooms 0–3 (y < 6.6) and north rooms 4–7 (y > 8.6) open onto the corridor and onto their
//! neighbours through 1.2 × 2.1 m doors. Each room is built in its own frame and placed rigidly, so
//! textures follow the room; south rooms 1 and 2 share their seed and door layout and are exact
//! copies ([`TWIN_ROOMS`]): a revisit detector has to tell them apart by where they are.

use crate::scene::{Builder, ROOM_HEIGHT_M, Texture, chair, floor_lamp, jitter_color, shelf, sofa, table};
use crate::trajectory::{FPS, look_rotation};
use s3slam_math::{Rng, Se3, Trajectory, TriMesh, Vec3};
use std::f64::consts::{FRAC_PI_2, PI, TAU};

/// Room pitch along x (wall centre to wall centre), metres.
pub const FLOOR_ROOM_X_M: f64 = 7.6;
/// Room depth along y (outer wall centre to corridor wall centre), metres.
pub const FLOOR_ROOM_Y_M: f64 = 6.6;
/// Corridor width (wall centre to wall centre), metres.
pub const FLOOR_CORRIDOR_Y_M: f64 = 2.0;
/// Rooms on each side of the corridor.
pub const FLOOR_ROOMS_PER_SIDE: usize = 4;
/// Wall thickness; each side's surface is built by the space it faces, metres.
pub const WALL_THICKNESS_M: f64 = 0.12;
/// Door opening width, metres.
pub const DOOR_WIDTH_M: f64 = 1.2;
/// Door opening height, metres.
pub const DOOR_HEIGHT_M: f64 = 2.1;
/// Frames of one lap of the walk at 30 Hz; `floor_trajectory` repeats the lap beyond it.
pub const FLOOR_LOOP_FRAMES: usize = 2000;
/// The two rooms (indices of [`floor_rooms`]) that are exact copies of each other.
pub const TWIN_ROOMS: [usize; 2] = [1, 2];
/// Radius of the walk's corners, metres.
const CORNER_RADIUS_M: f64 = 2.0;

/// Outer extent of the floor (x, y), metres.
pub fn floor_size_m() -> (f64, f64) {
    (FLOOR_ROOMS_PER_SIDE as f64 * FLOOR_ROOM_X_M, 2.0 * FLOOR_ROOM_Y_M + FLOOR_CORRIDOR_Y_M)
}

/// One room of the floor: its interior box, in its own frame, is `[−half_x, half_x] ×
/// [−half_y, half_y] × [0, ROOM_HEIGHT_M]` with the corridor door in the wall at +y.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FloorRoom {
    /// 0–3: south side, west to east; 4–7: north side, west to east.
    pub index: usize,
    /// The room's frame in the world: a translation to the floor-level centre, turned by π about z
    /// for the north rooms so that the room's +y always faces the corridor.
    pub world_from_room: Se3,
    /// Interior half extent along the room's x, metres.
    pub half_x: f64,
    /// Interior half extent along the room's y, metres.
    pub half_y: f64,
    /// Doors in the walls at the room's −x and +x (to the neighbouring rooms).
    pub door_neg_x: bool,
    /// See `door_neg_x`.
    pub door_pos_x: bool,
    /// Seed of the furniture and textures (equal for the twins).
    pub seed: u64,
}

impl FloorRoom {
    /// Whether the world point lies inside the room's interior (any height).
    pub fn contains_xy(&self, p_world: &Vec3) -> bool {
        let p = self.world_from_room.inverse().transform_point(p_world);
        p.x.abs() < self.half_x && p.y.abs() < self.half_y
    }
}

/// The eight rooms of the floor for `seed`.
pub fn floor_rooms(seed: u64) -> Vec<FloorRoom> {
    let n = FLOOR_ROOMS_PER_SIDE;
    let half_t = WALL_THICKNESS_M / 2.0;
    let (half_x, half_y) = (FLOOR_ROOM_X_M / 2.0 - half_t, FLOOR_ROOM_Y_M / 2.0 - half_t);
    let north_y = FLOOR_ROOM_Y_M + FLOOR_CORRIDOR_Y_M + FLOOR_ROOM_Y_M / 2.0;
    (0..2 * n)
        .map(|index| {
            let (k, north) = (index % n, index >= n);
            let x = (k as f64 + 0.5) * FLOOR_ROOM_X_M;
            let (y, rotation) = if north {
                (north_y, s3slam_math::So3::exp(&Vec3::new(0.0, 0.0, PI)))
            } else {
                (FLOOR_ROOM_Y_M / 2.0, s3slam_math::So3::identity())
            };
            // The twins share one seed; every other room has its own.
            let room_seed = if index == TWIN_ROOMS[1] { TWIN_ROOMS[0] } else { index };
            let seed = seed.wrapping_mul(0x9E37_79B9).wrapping_add(room_seed as u64 + 1);
            // A north room is turned by π, so its +x looks west.
            let (west, east) = (k > 0, k + 1 < n);
            let (door_neg_x, door_pos_x) = if north { (east, west) } else { (west, east) };
            FloorRoom {
                index,
                world_from_room: Se3::new(rotation, Vec3::new(x, y, 0.0)),
                half_x,
                half_y,
                door_neg_x,
                door_pos_x,
                seed,
            }
        })
        .collect()
}

/// A rectangle of the surface, oriented so that its normal is `normal`'s side.
fn face(b: &mut Builder, origin: Vec3, u: Vec3, v: Vec3, normal: Vec3, tex: &Texture) {
    if u.cross(&v).dot(&normal) > 0.0 { b.quad(origin, u, v, tex) } else { b.quad(origin, v, u, tex) }
}

/// One wall seen from the inside: the face from `start` along the unit `along` for `length`,
/// facing `inward`, full height, with door openings centred `doors` metres (sorted) along it. Each
/// opening is lined by its jambs, lintel and threshold to half the wall's thickness, so the rooms on
/// both sides together close it.
#[allow(clippy::too_many_arguments)]
fn wall(
    b: &mut Builder,
    start: Vec3,
    along: Vec3,
    length: f64,
    inward: Vec3,
    doors: &[f64],
    wall_tex: &Texture,
    floor_tex: &Texture,
) {
    let z = Vec3::z();
    let (half_w, h) = (DOOR_WIDTH_M / 2.0, ROOM_HEIGHT_M);
    let out = -inward * (WALL_THICKNESS_M / 2.0);
    let mut s = 0.0;
    for &c in doors {
        let o = start + along * (c - half_w);
        face(b, start + along * s, along * (c - half_w - s), z * h, inward, wall_tex);
        face(b, o + z * DOOR_HEIGHT_M, along * DOOR_WIDTH_M, z * (h - DOOR_HEIGHT_M), inward, wall_tex);
        face(b, o, out, z * DOOR_HEIGHT_M, along, wall_tex);
        face(b, o + along * DOOR_WIDTH_M, out, z * DOOR_HEIGHT_M, -along, wall_tex);
        face(b, o + z * DOOR_HEIGHT_M, along * DOOR_WIDTH_M, out, -z, wall_tex);
        face(b, o, along * DOOR_WIDTH_M, out, z, floor_tex);
        s = c + half_w;
    }
    face(b, start + along * s, along * (length - s), z * h, inward, wall_tex);
}

/// The shell of the box `[x0, x1] × [y0, y1] × [0, ROOM_HEIGHT_M]` seen from inside: floor,
/// ceiling and four walls; `doors[w]` lists the door centres along wall w (−x, +x, −y, +y walls, each
/// measured from its corner at the lower coordinate).
fn shell(b: &mut Builder, lo: [f64; 2], hi: [f64; 2], doors: [&[f64]; 4], wall_tex: &Texture, floor_tex: &Texture) {
    let h = ROOM_HEIGHT_M;
    let (dx, dy) = (hi[0] - lo[0], hi[1] - lo[1]);
    let corner = Vec3::new(lo[0], lo[1], 0.0);
    let ceiling = Texture::Noise { base: [0.9, 0.9, 0.88], amp: 0.15, scale_m: 0.6 };
    face(b, corner, Vec3::new(dx, 0.0, 0.0), Vec3::new(0.0, dy, 0.0), Vec3::z(), floor_tex);
    face(b, corner + Vec3::z() * h, Vec3::new(dx, 0.0, 0.0), Vec3::new(0.0, dy, 0.0), -Vec3::z(), &ceiling);
    let walls = [
        (corner, Vec3::y(), dy, Vec3::x()),
        (Vec3::new(hi[0], lo[1], 0.0), Vec3::y(), dy, -Vec3::x()),
        (corner, Vec3::x(), dx, Vec3::y()),
        (Vec3::new(lo[0], hi[1], 0.0), Vec3::x(), dx, -Vec3::y()),
    ];
    for ((start, along, length, inward), doors) in walls.into_iter().zip(doors) {
        wall(b, start, along, length, inward, doors, wall_tex, floor_tex);
    }
}

/// A room in its own frame: the shell with its doors, and furniture along the walls that keeps
/// the centre (|x|, |y| < 2 m) and the lanes to the doors (|x| or |y| < 0.6 m) free for the walk.
fn room_mesh(room: &FloorRoom) -> TriMesh {
    let mut rng = Rng::new(room.seed);
    let mut b = Builder { mesh: TriMesh::default(), seed: room.seed };
    let (hx, hy) = (room.half_x, room.half_y);
    let wall_tex = Texture::Noise { base: jitter_color(&mut rng, [0.78, 0.74, 0.66], 0.12), amp: 0.35, scale_m: 0.4 };
    let floor_tex = if rng.uniform_f64(0.0, 1.0) < 0.5 {
        Texture::Tiles {
            a: jitter_color(&mut rng, [0.72, 0.7, 0.66], 0.08),
            b: jitter_color(&mut rng, [0.45, 0.42, 0.4], 0.08),
            tile_m: 0.5,
        }
    } else {
        Texture::Wood {
            a: jitter_color(&mut rng, [0.6, 0.45, 0.3], 0.08),
            b: jitter_color(&mut rng, [0.45, 0.3, 0.18], 0.05),
            period_m: 0.15,
            axis: 0,
        }
    };
    let side_door: &[f64] = &[hy];
    let doors: [&[f64]; 4] =
        [if room.door_neg_x { side_door } else { &[] }, if room.door_pos_x { side_door } else { &[] }, &[], &[hx]];
    shell(&mut b, [-hx, -hy], [hx, hy], doors, &wall_tex, &floor_tex);

    // A rug in the middle, and a skirting board along the door-less far wall.
    let rug = Texture::Noise { base: jitter_color(&mut rng, [0.5, 0.35, 0.3], 0.25), amp: 0.8, scale_m: 0.12 };
    b.solid([-1.2, -0.8, 0.0], [1.2, 0.8, 0.01], &rug);
    let skirting = Texture::Noise { base: [0.95, 0.95, 0.93], amp: 0.1, scale_m: 0.2 };
    b.solid([-hx, -hy, 0.0], [hx, -hy + 0.015, 0.08], &skirting);

    // Desk and chairs at the far wall, shelf on the −x wall, sofa beside the corridor door.
    let tx = 1.9 + rng.uniform_f64(-0.2, 0.2);
    table(&mut b, &mut rng, tx, -hy + 0.45, 1.4, 0.8);
    chair(&mut b, &mut rng, tx - 0.35, -hy + 1.0, -1.0);
    chair(&mut b, &mut rng, tx + 0.4, -hy + 1.0, -1.0);
    let shelf_y = -hy + 1.3 + rng.uniform_f64(0.0, 0.3);
    shelf(&mut b, &mut rng, -hx, shelf_y);
    let sofa_tex = Texture::Noise { base: jitter_color(&mut rng, [0.55, 0.25, 0.2], 0.2), amp: 0.4, scale_m: 0.12 };
    let sx = -2.2 + rng.uniform_f64(-0.2, 0.2);
    sofa(&mut b, &sofa_tex, sx, hy);
    let cab = Texture::Wood { a: [0.3, 0.3, 0.32], b: [0.42, 0.4, 0.38], period_m: 0.12, axis: 2 };
    b.solid([hx - 0.6, hy - 1.3, 0.0], [hx - 0.02, hy - 0.5, 1.1], &cab);
    let crate_tex = Texture::Wood { a: [0.75, 0.6, 0.35], b: [0.6, 0.45, 0.25], period_m: 0.09, axis: 0 };
    b.solid([-hx + 0.5, -hy + 0.3, 0.0], [-hx + 1.1, -hy + 0.8, 0.5], &crate_tex);
    floor_lamp(&mut b, hx - 0.4, -1.5 + rng.uniform_f64(-0.2, 0.2));

    // Pictures on the far wall and on the +x wall, clear of its door.
    let tex = Texture::Noise { base: jitter_color(&mut rng, [0.5, 0.5, 0.5], 0.35), amp: 0.9, scale_m: 0.1 };
    let px = rng.uniform_f64(-1.0, 0.0);
    b.solid([px - 0.45, -hy + 0.001, 1.3], [px + 0.45, -hy + 0.03, 1.9], &tex);
    let tex = Texture::Noise { base: jitter_color(&mut rng, [0.5, 0.5, 0.5], 0.35), amp: 0.9, scale_m: 0.1 };
    let py = rng.uniform_f64(-2.3, -1.6);
    b.solid([hx - 0.03, py - 0.55, 1.3], [hx - 0.001, py + 0.55, 1.9], &tex);
    b.mesh
}

/// The corridor, in world coordinates: its shell with a door to each room, low cabinets against
/// the south wall and pictures on the north wall between the doors.
fn corridor_mesh(seed: u64) -> TriMesh {
    let mut rng = Rng::new(seed ^ 0xC044_1D0E);
    let mut b = Builder { mesh: TriMesh::default(), seed };
    let half_t = WALL_THICKNESS_M / 2.0;
    let (size_x, _) = floor_size_m();
    let (lo, hi) = ([half_t, FLOOR_ROOM_Y_M + half_t], [size_x - half_t, FLOOR_ROOM_Y_M + FLOOR_CORRIDOR_Y_M - half_t]);
    let doors: Vec<f64> = (0..FLOOR_ROOMS_PER_SIDE).map(|k| (k as f64 + 0.5) * FLOOR_ROOM_X_M - half_t).collect();
    let wall_tex = Texture::Noise { base: jitter_color(&mut rng, [0.7, 0.75, 0.78], 0.05), amp: 0.3, scale_m: 0.5 };
    let floor_tex = Texture::Tiles { a: [0.6, 0.62, 0.6], b: [0.35, 0.36, 0.38], tile_m: 0.4 };
    shell(&mut b, lo, hi, [&[], &[], &doors, &doors], &wall_tex, &floor_tex);
    for k in 1..FLOOR_ROOMS_PER_SIDE {
        let x = k as f64 * FLOOR_ROOM_X_M;
        let tex = Texture::Wood {
            a: jitter_color(&mut rng, [0.5, 0.4, 0.3], 0.15),
            b: [0.3, 0.25, 0.2],
            period_m: 0.1,
            axis: 0,
        };
        b.solid([x - 0.8, lo[1], 0.0], [x + 0.8, lo[1] + 0.45, 0.9], &tex);
        let tex = Texture::Noise { base: jitter_color(&mut rng, [0.5, 0.5, 0.5], 0.35), amp: 0.9, scale_m: 0.1 };
        b.solid([x - 0.6, hi[1] - 0.03, 1.2], [x + 0.6, hi[1] - 0.001, 1.9], &tex);
    }
    b.mesh
}

/// Builds the floor for `seed`: about 1.6 M faces (every face subdivided to [`CELL_M`]); every
/// call with the same seed gives the same mesh.
pub fn procedural_floor(seed: u64) -> TriMesh {
    let mut mesh = corridor_mesh(seed);
    for room in floor_rooms(seed) {
        let mut local = room_mesh(&room);
        for p in &mut local.positions {
            let w = room.world_from_room.transform_point(&Vec3::new(p[0] as f64, p[1] as f64, p[2] as f64));
            *p = [w.x as f32, w.y as f32, w.z as f32];
        }
        mesh.append(&local);
    }
    mesh
}

/// The walk's corners: the centres of the four corner rooms, anticlockwise from the south-west.
fn walk_corners() -> [[f64; 2]; 4] {
    let (x0, x1) = (FLOOR_ROOM_X_M / 2.0, (FLOOR_ROOMS_PER_SIDE as f64 - 0.5) * FLOOR_ROOM_X_M);
    let (y0, y1) = (FLOOR_ROOM_Y_M / 2.0, FLOOR_ROOM_Y_M * 1.5 + FLOOR_CORRIDOR_Y_M);
    [[x0, y0], [x1, y0], [x1, y1], [x0, y1]]
}

/// Length of one lap: the rectangle through the corner rooms' centres with rounded corners, metres.
pub fn floor_loop_length_m() -> f64 {
    let c = walk_corners();
    let (w, h) = (c[1][0] - c[0][0], c[2][1] - c[1][1]);
    2.0 * (w + h) - 8.0 * CORNER_RADIUS_M + TAU * CORNER_RADIUS_M
}

/// Position (x, y) and heading (radians from +x) `s` metres along the lap, which starts in the
/// south-west room heading east, runs anticlockwise (east through the south rooms, north across
/// the corridor, west through the north rooms, south back across it) and is C¹.
fn walk_at(s: f64) -> ([f64; 2], f64) {
    let c = walk_corners();
    let r = CORNER_RADIUS_M;
    let mut s = s.rem_euclid(floor_loop_length_m());
    // Side i runs from corner i to corner i + 1, then turns left by a quarter arc about the
    // point r inside corner i + 1.
    for i in 0..4 {
        let (a, b) = (c[i], c[(i + 1) % 4]);
        let heading = i as f64 * FRAC_PI_2;
        let dir = [heading.cos(), heading.sin()];
        let straight = ((b[0] - a[0]).abs() + (b[1] - a[1]).abs()) - 2.0 * r;
        if s <= straight {
            return ([a[0] + dir[0] * (r + s), a[1] + dir[1] * (r + s)], heading);
        }
        s -= straight;
        let arc = FRAC_PI_2 * r;
        if s <= arc || i == 3 {
            let left = [-dir[1], dir[0]];
            let centre = [b[0] - dir[0] * r + left[0] * r, b[1] - dir[1] * r + left[1] * r];
            let phi = s.min(arc) / r;
            // The position on the arc: −left·r from the centre, turned by phi.
            let (cos, sin) = (phi.cos(), phi.sin());
            let off = [-left[0] * r, -left[1] * r];
            let p = [centre[0] + off[0] * cos - off[1] * sin, centre[1] + off[0] * sin + off[1] * cos];
            return (p, heading + phi);
        }
        s -= arc;
    }
    unreachable!("s is reduced modulo the lap length")
}

/// The walk's pose at `t_s` seconds: constant speed along the lap (one lap per
/// [`FLOOR_LOOP_FRAMES`] frames, about 0.9 m/s), a ±0.5 rad look-around about the heading, and
/// gentle pitch, roll and height changes. Every periodic term makes whole cycles per lap, so the
/// pose at the end of a lap is the start pose.
pub fn floor_pose(t_s: f64) -> Se3 {
    let lap_s = FLOOR_LOOP_FRAMES as f64 / FPS;
    let phase = (t_s / lap_s).rem_euclid(1.0);
    let (xy, heading) = walk_at(phase * floor_loop_length_m());
    let yaw = heading + 0.5 * (TAU * 8.0 * phase).sin();
    let pitch = -0.12 + 0.1 * (TAU * 7.0 * phase).sin();
    let roll = 0.03 * (TAU * 9.0 * phase).sin();
    let height = 1.45 + 0.05 * (TAU * 13.0 * phase).sin();
    Se3::new(look_rotation(yaw, pitch, roll), Vec3::new(xy[0], xy[1], height))
}

/// `n_frames` poses of the walk at 30 Hz, timestamps `i / 30` s.
pub fn floor_trajectory(n_frames: usize) -> Trajectory {
    crate::trajectory::sample_path(n_frames, floor_pose)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::scene::CELL_M;
    use s3slam_math::PinholeCamera;
    use s3slam_mesh::MeshRaycaster;

    #[test]
    fn the_floor_is_a_valid_mesh_of_the_stated_size_and_deterministic() {
        let m = procedural_floor(0);
        assert!(m.validate().is_ok());
        let (sx, sy) = floor_size_m();
        assert!(sx >= 30.0 && sy >= 15.0);
        let bounds = m.bounds();
        let t = WALL_THICKNESS_M / 2.0;
        assert!((bounds.min - Vec3::new(t, t, 0.0)).norm() < 1e-4, "{:?}", bounds.min);
        assert!((bounds.max - Vec3::new(sx - t, sy - t, ROOM_HEIGHT_M)).norm() < 1e-4, "{:?}", bounds.max);
        assert!(m.num_faces() > 1_000_000 && m.num_faces() < 3_000_000, "{} faces", m.num_faces());
        assert_eq!(m, procedural_floor(0));
        assert_ne!(m.colors, procedural_floor(1).colors);
    }

    #[test]
    fn the_twin_rooms_are_copies_and_the_others_differ() {
        let rooms = floor_rooms(3);
        let local = |i: usize| room_mesh(&rooms[i]);
        let [a, b] = TWIN_ROOMS;
        assert_eq!(local(a), local(b), "the twins are the same room");
        for i in (0..rooms.len()).filter(|i| !TWIN_ROOMS.contains(i)) {
            assert_ne!(local(i).colors, local(a).colors, "room {i} differs from the twins");
        }
        // Both twins have doors on both sides and sit on the same side of the corridor.
        assert!(rooms[a].door_neg_x && rooms[a].door_pos_x && rooms[b].door_neg_x && rooms[b].door_pos_x);
        assert_eq!(rooms[a].world_from_room.rotation, rooms[b].world_from_room.rotation);
    }

    #[test]
    fn the_walk_is_a_closed_loop_at_walking_speed_through_every_room() {
        let n = FLOOR_LOOP_FRAMES;
        let traj = floor_trajectory(n + 1);
        let (first, last) = (traj.poses[0].world_from_cam, traj.poses[n].world_from_cam);
        let back = first.inverse() * last;
        assert!(back.translation.norm() < 1e-9 && back.rotation.angle() < 1e-9, "the lap ends where it began");
        let (mut v_max, mut w_max, mut v_sum) = (0.0f64, 0.0f64, 0.0);
        for w in traj.poses.windows(2) {
            let rel = w[0].world_from_cam.inverse() * w[1].world_from_cam;
            let v = rel.translation.norm() * FPS;
            v_sum += v;
            v_max = v_max.max(v);
            w_max = w_max.max(rel.rotation.angle() * FPS);
        }
        let v_mean = v_sum / n as f64;
        assert!((v_mean - floor_loop_length_m() / (n as f64 / FPS)).abs() < 0.02, "mean speed {v_mean}");
        assert!(v_max < 1.0, "peak speed {v_max} m/s");
        assert!(w_max < 1.2, "peak angular rate {w_max} rad/s");
        // The heading is continuous (C¹ path), and every room is visited.
        for i in 0..400 {
            let (s0, s1) = (i as f64 * 0.15, (i as f64 + 1.0) * 0.15);
            let (p0, h0) = walk_at(s0);
            let (p1, h1) = walk_at(s1);
            let step = ((p1[0] - p0[0]).powi(2) + (p1[1] - p0[1]).powi(2)).sqrt();
            let turn = (h1 - h0 + PI).rem_euclid(TAU) - PI;
            assert!((step - 0.15).abs() < 1e-3 && turn.abs() < 0.08, "at {s0} m: step {step}, turn {turn}");
        }
        for room in floor_rooms(0) {
            let inside = traj.poses.iter().filter(|p| room.contains_xy(&p.world_from_cam.translation)).count();
            assert!(inside > 100, "room {} has {inside} poses", room.index);
        }
    }

    #[test]
    fn the_walk_keeps_clear_of_every_surface_and_every_view_sees_the_closed_shell() {
        let mesh = procedural_floor(0);
        let traj = floor_trajectory(FLOOR_LOOP_FRAMES);
        let positions: Vec<Vec3> =
            mesh.positions.iter().map(|p| Vec3::new(p[0] as f64, p[1] as f64, p[2] as f64)).collect();
        for pose in traj.poses.iter().step_by(20) {
            let c = pose.world_from_cam.translation;
            let nearest = positions.iter().map(|p| (p - c).norm()).fold(f64::INFINITY, f64::min);
            assert!(nearest > 0.4 + CELL_M, "at t = {} s the camera is {nearest} m from the mesh", pose.timestamp);
        }
        // Every ray of every view hits a surface (the shells and door linings leave no gaps), and
        // most of the view is within a depth sensor's range.
        let rc = MeshRaycaster::new(&mesh).unwrap();
        let camera = PinholeCamera { width: 64, height: 48, fx: 52.5, fy: 52.5, cx: 31.5, cy: 23.5 };
        for pose in traj.poses.iter().step_by(50) {
            let depth = rc.render_depth(&camera, &pose.world_from_cam);
            let hits = depth.iter().filter(|d| **d > 0.0).count();
            assert_eq!(hits, depth.len(), "at t = {} s: {} rays escape", pose.timestamp, depth.len() - hits);
            let near = depth.iter().filter(|d| **d < 8.0).count() as f64 / depth.len() as f64;
            assert!(near > 0.6, "at t = {} s only {near} of the view is nearer than 8 m", pose.timestamp);
        }
    }
}
