//! The built-in procedural indoor scene (part 4): a furnished 6 × 5 × 3 m room as a
//! coloured triangle mesh, so the demo, tests and benchmarks need no data.
//!
//! World frame: z up, floor at z = 0, the room spans x ∈ [−3, 3], y ∈ [−2.5, 2.5]. Every face
//! is subdivided into cells of at most [`CELL_M`], and colours are procedural textures sampled
//! at the vertices (value noise, floor tiles, wood grain), so colour varies across surfaces as
//! photometric tracking needs. The seed moves furniture and picks colours; the layout keeps the
//! central region (|x| < 1.5, |y| < 1.1) free for the default trajectory.

use s3slam_math::{Rng, TriMesh, Vec3};

/// Longest cell edge of the subdivided faces, in metres.
pub const CELL_M: f64 = 0.05;
/// Half extents of the room (x, y) and its height, in metres.
pub const ROOM_HALF_X_M: f64 = 3.0;
/// Half extent of the room along y, in metres.
pub const ROOM_HALF_Y_M: f64 = 2.5;
/// Ceiling height, in metres.
pub const ROOM_HEIGHT_M: f64 = 3.0;

/// A procedural surface colour, evaluated at a world point.
#[derive(Clone, Copy, Debug)]
pub(crate) enum Texture {
    /// Base colour modulated by multi-octave value noise of feature size `scale_m`.
    Noise { base: [f64; 3], amp: f64, scale_m: f64 },
    /// Square floor tiles of side `tile_m` in two colours, with dark grout and noise.
    Tiles { a: [f64; 3], b: [f64; 3], tile_m: f64 },
    /// Wood: stripes of period `period_m` across `axis`, warped by noise.
    Wood { a: [f64; 3], b: [f64; 3], period_m: f64, axis: usize },
}

/// Hash of an integer lattice point to [0, 1), from the seeded RNG.
fn lattice(seed: u64, i: i64, j: i64, k: i64) -> f64 {
    let key = (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (j as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
        ^ (k as u64).wrapping_mul(0x1656_67B1_9E37_79F9);
    Rng::new(seed).fork(key).next_f64()
}

/// Smooth (C¹) trilinear value noise in [0, 1) at `p / scale`.
fn value_noise(seed: u64, p: &Vec3, scale: f64) -> f64 {
    let q = p / scale;
    let base = [q.x.floor(), q.y.floor(), q.z.floor()];
    let smooth = |x: f64| x * x * (3.0 - 2.0 * x);
    let f = [smooth(q.x - base[0]), smooth(q.y - base[1]), smooth(q.z - base[2])];
    let mut acc = 0.0;
    for corner in 0..8 {
        let bit = |b: usize| ((corner >> b) & 1) as i64;
        let w: f64 = (0..3).map(|k| if bit(k) == 1 { f[k] } else { 1.0 - f[k] }).product();
        acc += w * lattice(seed, base[0] as i64 + bit(0), base[1] as i64 + bit(1), base[2] as i64 + bit(2));
    }
    acc
}

/// Three octaves of value noise, centred on 0, roughly in [−0.5, 0.5].
fn fbm(seed: u64, p: &Vec3, scale: f64) -> f64 {
    (0..3).map(|o| value_noise(seed.wrapping_add(o), p, scale / (1 << o) as f64) / (1 << o) as f64).sum::<f64>() / 1.75
        - 0.5
}

fn mix(a: &[f64; 3], b: &[f64; 3], t: f64) -> [f64; 3] {
    [a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t, a[2] + (b[2] - a[2]) * t]
}

impl Texture {
    fn color(&self, seed: u64, p: &Vec3) -> [u8; 3] {
        let rgb = match *self {
            Texture::Noise { base, amp, scale_m } => {
                let n = fbm(seed, p, scale_m);
                base.map(|c| c * (1.0 + amp * 2.0 * n))
            }
            Texture::Tiles { a, b, tile_m } => {
                let (i, j) = ((p.x / tile_m).floor() as i64, (p.y / tile_m).floor() as i64);
                let tile = if (i + j).rem_euclid(2) == 0 { a } else { b };
                // Grout: within 1.5 cm of a tile border.
                let edge = |x: f64| {
                    let r = x.rem_euclid(tile_m);
                    r.min(tile_m - r)
                };
                let grout = edge(p.x).min(edge(p.y)) < 0.015;
                let n = fbm(seed, p, 0.15);
                let c = if grout { [0.25, 0.24, 0.22] } else { tile };
                c.map(|c| c * (1.0 + 0.5 * n))
            }
            Texture::Wood { a, b, period_m, axis } => {
                let warp = 0.6 * fbm(seed, p, 0.3);
                let phase = (p[axis] / period_m + warp) * std::f64::consts::TAU;
                let t = 0.5 + 0.5 * phase.sin();
                let n = fbm(seed ^ 0xABCD, p, 0.04);
                mix(&a, &b, t).map(|c| c * (1.0 + 0.3 * n))
            }
        };
        rgb.map(|c| (c * 255.0).round().clamp(0.0, 255.0) as u8)
    }
}

/// Incremental scene builder: appends subdivided, textured quads and boxes.
pub(crate) struct Builder {
    pub(crate) mesh: TriMesh,
    pub(crate) seed: u64,
}

impl Builder {
    /// A grid of cells over the parallelogram `origin + s·u + t·v`, s, t ∈ [0, 1]; its face
    /// normal is u × v.
    pub(crate) fn quad(&mut self, origin: Vec3, u: Vec3, v: Vec3, tex: &Texture) {
        let nu = (u.norm() / CELL_M).ceil().max(1.0) as u32;
        let nv = (v.norm() / CELL_M).ceil().max(1.0) as u32;
        let first = self.mesh.positions.len() as u32;
        for j in 0..=nv {
            for i in 0..=nu {
                let p = origin + u * (i as f64 / nu as f64) + v * (j as f64 / nv as f64);
                self.mesh.positions.push([p.x as f32, p.y as f32, p.z as f32]);
                self.mesh.colors.push(tex.color(self.seed, &p));
            }
        }
        let at = |i: u32, j: u32| first + j * (nu + 1) + i;
        for j in 0..nv {
            for i in 0..nu {
                let (a, b, c, d) = (at(i, j), at(i + 1, j), at(i + 1, j + 1), at(i, j + 1));
                self.mesh.faces.push([a, b, c]);
                self.mesh.faces.push([a, c, d]);
            }
        }
    }

    /// An axis-aligned box; normals point out, or into the box when `inward` (the room shell).
    /// `bottom = false` leaves out the face at `lo.z` (furniture standing on the floor).
    fn cuboid(&mut self, lo: Vec3, hi: Vec3, tex: &Texture, inward: bool, bottom: bool) {
        let d = hi - lo;
        let (ex, ey, ez) = (Vec3::new(d.x, 0.0, 0.0), Vec3::new(0.0, d.y, 0.0), Vec3::new(0.0, 0.0, d.z));
        // (origin, u, v) with u × v pointing out of the box.
        let mut sides = vec![(lo, ez, ey), (lo + ex, ey, ez), (lo, ex, ez), (lo + ey, ez, ex), (lo + ez, ex, ey)];
        if bottom {
            sides.push((lo, ey, ex));
        }
        for (o, u, v) in sides {
            if inward { self.quad(o, v, u, tex) } else { self.quad(o, u, v, tex) }
        }
    }

    /// A box standing on the floor (or on something) from `lo` to `hi`.
    pub(crate) fn solid(&mut self, lo: [f64; 3], hi: [f64; 3], tex: &Texture) {
        self.cuboid(Vec3::from(lo), Vec3::from(hi), tex, false, lo[2] > 0.0);
    }
}

/// A random colour near `base` (each channel ±`spread`).
pub(crate) fn jitter_color(rng: &mut Rng, base: [f64; 3], spread: f64) -> [f64; 3] {
    base.map(|c| (c + rng.uniform_f64(-spread, spread)).clamp(0.05, 0.95))
}

/// Table with four thin legs at (x, y) (centre of the top), top size `w × d`.
pub(crate) fn table(b: &mut Builder, rng: &mut Rng, x: f64, y: f64, w: f64, d: f64) {
    let wood = Texture::Wood {
        a: jitter_color(rng, [0.55, 0.36, 0.2], 0.08),
        b: jitter_color(rng, [0.38, 0.22, 0.1], 0.05),
        period_m: 0.07,
        axis: 0,
    };
    let h = 0.75;
    b.solid([x - w / 2.0, y - d / 2.0, h - 0.04], [x + w / 2.0, y + d / 2.0, h], &wood);
    let leg = 0.04;
    for (sx, sy) in [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)] {
        let cx = x + sx * (w / 2.0 - 0.06);
        let cy = y + sy * (d / 2.0 - 0.06);
        b.solid([cx - leg / 2.0, cy - leg / 2.0, 0.0], [cx + leg / 2.0, cy + leg / 2.0, h - 0.04], &wood);
    }
    // A few objects on the table.
    for k in 0..3 {
        let s = rng.uniform_f64(0.08, 0.2);
        let ox = x - w / 2.0 + 0.2 + k as f64 * (w - 0.4) / 2.0 + rng.uniform_f64(-0.05, 0.05);
        let oy = y + rng.uniform_f64(-d / 4.0, d / 4.0);
        let tex = Texture::Noise { base: jitter_color(rng, [0.5, 0.5, 0.5], 0.4), amp: 0.4, scale_m: 0.05 };
        b.solid([ox - s / 2.0, oy - s / 2.0, h], [ox + s / 2.0, oy + s / 2.0, h + rng.uniform_f64(0.05, 0.3)], &tex);
    }
}

/// Chair facing +y or −y (`facing` = ±1): thin legs, seat, backrest.
pub(crate) fn chair(b: &mut Builder, rng: &mut Rng, x: f64, y: f64, facing: f64) {
    let tex = Texture::Noise { base: jitter_color(rng, [0.2, 0.3, 0.5], 0.15), amp: 0.5, scale_m: 0.08 };
    let (s, h, leg) = (0.22, 0.45, 0.03);
    b.solid([x - s, y - s, h - 0.04], [x + s, y + s, h], &tex);
    for (sx, sy) in [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)] {
        let (cx, cy) = (x + sx * (s - 0.03), y + sy * (s - 0.03));
        b.solid([cx - leg / 2.0, cy - leg / 2.0, 0.0], [cx + leg / 2.0, cy + leg / 2.0, h - 0.04], &tex);
    }
    let back_y = y - facing * (s - 0.02);
    b.solid([x - s, back_y - 0.02, h], [x + s, back_y + 0.02, h + 0.45], &tex);
}

/// Open bookshelf against the wall at x = `wall_x` (facing +x), centred at `y`: two sides, back,
/// five boards, books.
pub(crate) fn shelf(b: &mut Builder, rng: &mut Rng, wall_x: f64, y: f64) {
    let wood = Texture::Wood { a: [0.85, 0.78, 0.65], b: [0.7, 0.6, 0.45], period_m: 0.05, axis: 1 };
    let x0 = wall_x + 0.01;
    let (depth, width, height, t) = (0.35, 1.0, 1.8, 0.02);
    let (y0, y1) = (y - width / 2.0, y + width / 2.0);
    b.solid([x0, y0, 0.0], [x0 + depth, y0 + t, height], &wood);
    b.solid([x0, y1 - t, 0.0], [x0 + depth, y1, height], &wood);
    b.solid([x0, y0 + t, 0.0], [x0 + 0.015, y1 - t, height], &wood);
    for k in 0..5 {
        let z = 0.05 + k as f64 * (height - 0.07) / 4.0;
        b.solid([x0 + 0.015, y0 + t, z], [x0 + depth, y1 - t, z + t], &wood);
        if k == 4 {
            break;
        }
        // Books: thin boxes of random height and colour.
        let mut yy = y0 + t + 0.01;
        while yy < y1 - t - 0.1 {
            let bw = rng.uniform_f64(0.03, 0.07);
            let bh = rng.uniform_f64(0.18, 0.32);
            let bd = rng.uniform_f64(0.2, 0.3);
            let tex = Texture::Noise { base: jitter_color(rng, [0.5, 0.4, 0.4], 0.4), amp: 0.3, scale_m: 0.05 };
            b.solid([x0 + 0.02, yy, z + t], [x0 + 0.02 + bd, yy + bw, z + t + bh], &tex);
            yy += bw + rng.uniform_f64(0.0, 0.04);
        }
    }
}

/// Sofa of length 2 m against the wall y = `wall_y` (facing −y), centred at x = `x`: seat,
/// backrest and two arms.
pub(crate) fn sofa(b: &mut Builder, tex: &Texture, x: f64, wall_y: f64) {
    let (sx, hy) = (x, wall_y);
    b.solid([sx - 1.0, hy - 0.9, 0.0], [sx + 1.0, hy - 0.02, 0.42], tex);
    b.solid([sx - 1.0, hy - 0.25, 0.42], [sx + 1.0, hy - 0.02, 0.85], tex);
    b.solid([sx - 1.0, hy - 0.9, 0.42], [sx - 0.82, hy - 0.25, 0.6], tex);
    b.solid([sx + 0.82, hy - 0.9, 0.42], [sx + 1.0, hy - 0.25, 0.6], tex);
}

/// Floor lamp at (x, y): a base, a 3 cm pole (thin structure) and a shade, 1.85 m tall.
pub(crate) fn floor_lamp(b: &mut Builder, x: f64, y: f64) {
    let (lx, ly) = (x, y);
    let metal = Texture::Noise { base: [0.2, 0.2, 0.22], amp: 0.3, scale_m: 0.05 };
    b.solid([lx - 0.15, ly - 0.15, 0.0], [lx + 0.15, ly + 0.15, 0.03], &metal);
    b.solid([lx - 0.015, ly - 0.015, 0.03], [lx + 0.015, ly + 0.015, 1.6], &metal);
    let shade = Texture::Noise { base: [0.9, 0.85, 0.6], amp: 0.2, scale_m: 0.05 };
    b.solid([lx - 0.2, ly - 0.2, 1.6], [lx + 0.2, ly + 0.2, 1.85], &shade);
}

/// Builds the procedural room for `seed`. About 0.15 M faces; every call with the same seed
/// gives the same mesh.
pub fn procedural_room(seed: u64) -> TriMesh {
    let mut rng = Rng::new(seed);
    let mut b = Builder { mesh: TriMesh::default(), seed };
    let (hx, hy, hz) = (ROOM_HALF_X_M, ROOM_HALF_Y_M, ROOM_HEIGHT_M);

    // Shell: walls, floor, ceiling, normals into the room.
    let wall = Texture::Noise { base: jitter_color(&mut rng, [0.78, 0.74, 0.66], 0.08), amp: 0.35, scale_m: 0.4 };
    let floor = Texture::Tiles {
        a: jitter_color(&mut rng, [0.72, 0.7, 0.66], 0.05),
        b: jitter_color(&mut rng, [0.45, 0.42, 0.4], 0.05),
        tile_m: 0.5,
    };
    let ceiling = Texture::Noise { base: [0.9, 0.9, 0.88], amp: 0.15, scale_m: 0.6 };
    let (lo, hi) = (Vec3::new(-hx, -hy, 0.0), Vec3::new(hx, hy, hz));
    let d = hi - lo;
    // Walls (inward normals): the four sides of the shell box.
    b.quad(lo, Vec3::new(0.0, d.y, 0.0), Vec3::new(0.0, 0.0, d.z), &wall); // x = −hx, normal +x
    b.quad(Vec3::new(hx, -hy, 0.0), Vec3::new(0.0, 0.0, d.z), Vec3::new(0.0, d.y, 0.0), &wall); // normal −x
    b.quad(lo, Vec3::new(0.0, 0.0, d.z), Vec3::new(d.x, 0.0, 0.0), &wall); // y = −hy, normal +y
    b.quad(Vec3::new(-hx, hy, 0.0), Vec3::new(d.x, 0.0, 0.0), Vec3::new(0.0, 0.0, d.z), &wall); // normal −y
    b.quad(lo, Vec3::new(d.x, 0.0, 0.0), Vec3::new(0.0, d.y, 0.0), &floor); // normal +z
    b.quad(Vec3::new(-hx, -hy, hz), Vec3::new(0.0, d.y, 0.0), Vec3::new(d.x, 0.0, 0.0), &ceiling); // −z

    // Skirting board along the walls: a thin ledge that gives small depth steps.
    let skirting = Texture::Noise { base: [0.95, 0.95, 0.93], amp: 0.1, scale_m: 0.2 };
    b.solid([-hx, -hy, 0.0], [hx, -hy + 0.015, 0.08], &skirting);
    b.solid([-hx, hy - 0.015, 0.0], [hx, hy, 0.08], &skirting);

    // Furniture along the walls; the centre stays free for the camera.
    let tx = 1.6 + rng.uniform_f64(-0.2, 0.2);
    table(&mut b, &mut rng, tx, -1.95, 1.4, 0.8);
    chair(&mut b, &mut rng, tx - 0.35, -1.4, -1.0);
    chair(&mut b, &mut rng, tx + 0.4, -1.4, -1.0);
    let shelf_y = rng.uniform_f64(-0.8, 0.3);
    shelf(&mut b, &mut rng, -hx, shelf_y);

    // Sofa against the wall y = +hy.
    let sofa_tex = Texture::Noise { base: jitter_color(&mut rng, [0.55, 0.25, 0.2], 0.1), amp: 0.4, scale_m: 0.12 };
    let sx = rng.uniform_f64(-0.6, 0.2);
    sofa(&mut b, &sofa_tex, sx, hy);

    // Cabinet in the corner (+x, +y) and a low box (−x, −y).
    let cab = Texture::Wood { a: [0.3, 0.3, 0.32], b: [0.42, 0.4, 0.38], period_m: 0.12, axis: 2 };
    b.solid([hx - 0.6, hy - 1.3, 0.0], [hx - 0.02, hy - 0.5, 1.1], &cab);
    let crate_tex = Texture::Wood { a: [0.75, 0.6, 0.35], b: [0.6, 0.45, 0.25], period_m: 0.09, axis: 0 };
    b.solid([-hx + 0.5, -hy + 0.3, 0.0], [-hx + 1.1, -hy + 0.8, 0.5], &crate_tex);

    // Floor lamp: a 3 cm pole with a shade (thin structure).
    let (lx, ly) = (hx - 0.4, -0.2 + rng.uniform_f64(-0.3, 0.3));
    floor_lamp(&mut b, lx, ly);

    // Pictures on the walls: thin framed boxes with strongly textured fronts.
    for (k, (x_or_y, on_x_wall)) in
        [(rng.uniform_f64(-1.0, 1.0), false), (rng.uniform_f64(-1.5, 0.5), true)].into_iter().enumerate()
    {
        let tex = Texture::Noise { base: jitter_color(&mut rng, [0.5, 0.5, 0.5], 0.35), amp: 0.9, scale_m: 0.1 };
        let (w, h, z0) = (0.9 + 0.2 * k as f64, 0.6, 1.3);
        if on_x_wall {
            b.solid([hx - 0.03, x_or_y - w / 2.0, z0], [hx - 0.001, x_or_y + w / 2.0, z0 + h], &tex);
        } else {
            b.solid([x_or_y - w / 2.0, -hy + 0.001, z0], [x_or_y + w / 2.0, -hy + 0.03, z0 + h], &tex);
        }
    }
    b.mesh
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn room_is_valid_deterministic_and_bounded() {
        let a = procedural_room(1);
        assert!(a.validate().is_ok());
        assert_eq!(a, procedural_room(1));
        assert_ne!(a.positions, procedural_room(2).positions, "the seed moves furniture");
        let bounds = a.bounds();
        assert!((bounds.min - Vec3::new(-3.0, -2.5, 0.0)).norm() < 1e-6, "{:?}", bounds.min);
        assert!((bounds.max - Vec3::new(3.0, 2.5, 3.0)).norm() < 1e-6, "{:?}", bounds.max);
        assert!(a.num_faces() > 100_000 && a.num_faces() < 400_000, "{} faces", a.num_faces());
        // Dense enough that no edge is longer than a cell diagonal.
        for f in a.faces.iter().step_by(97) {
            let p = |i: u32| a.vertex(i as usize);
            for (i, j) in [(0, 1), (1, 2), (2, 0)] {
                assert!((p(f[i]) - p(f[j])).norm() <= CELL_M * 2f64.sqrt() + 1e-6);
            }
        }
        // Nothing stands in the free centre region below the ceiling.
        for (i, p) in a.positions.iter().enumerate() {
            let inside = p[0].abs() < 1.5 && p[1].abs() < 1.1 && p[2] > 0.01 && p[2] < 2.99;
            assert!(!inside, "vertex {i} at {p:?} is in the camera's free region");
        }
    }

    #[test]
    fn textures_vary_over_surfaces() {
        let m = procedural_room(0);
        // Colour differences between neighbouring vertices of the floor grid (first floor quad).
        let distinct: std::collections::HashSet<[u8; 3]> = m.colors.iter().copied().collect();
        assert!(distinct.len() > 2000, "{} distinct colours", distinct.len());
        let grad: f64 = m
            .faces
            .iter()
            .take(20_000)
            .map(|f| {
                let (a, b) = (m.colors[f[0] as usize], m.colors[f[1] as usize]);
                (0..3).map(|k| (a[k] as f64 - b[k] as f64).abs()).sum::<f64>()
            })
            .sum::<f64>()
            / 20_000.0;
        assert!(grad > 1.0 && grad < 40.0, "mean neighbour colour step {grad}");
    }
}
