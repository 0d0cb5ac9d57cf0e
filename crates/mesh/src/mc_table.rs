//! The marching-cubes case table (docs/model.md §Meshing), derived here from the cube's face connectivity
//! rather than copied: for each of the 256 sign patterns, and each way of resolving its ambiguous
//! faces, the iso-contour segments of the six faces are chained into closed loops, and each loop is
//! triangulated with its winding chosen so that triangle normals point toward positive SDF.
//!
//! Conventions (shared with `marching_cubes.rs`):
//! - corner `c` in 0..8 sits at offset `(c & 1, (c >> 1) & 1, (c >> 2) & 1)`; bit `c` of a case is
//!   set when that corner is inside (SDF < 0);
//! - edge `e = 4·axis + k` runs along `axis` from its lower corner, whose two other coordinates
//!   (axis+1, axis+2 mod 3) are the bits of `k`;
//! - face `f = 2·axis + side` is the face at coordinate `side` along `axis`.
//!
//! Why this is watertight: the segments on a face depend only on the face's four corner signs and
//! on one bit (are the inside corners joined across an ambiguous face?), and the two cells sharing
//! a face compute that bit from the same four values (`faces_join_inside`), so neighbours agree on
//! every face's contour, and every crossed grid edge gets exactly one vertex shared by both sides.

use std::sync::OnceLock;

/// Offset of corner `c` along each axis.
pub(crate) const fn corner_offset(c: usize) -> [usize; 3] {
    [c & 1, (c >> 1) & 1, (c >> 2) & 1]
}

/// Edge `e`: its lower corner and its axis.
pub(crate) const fn edge_lower_corner(e: usize) -> (usize, usize) {
    let axis = e / 4;
    let k = e % 4;
    let o1 = (axis + 1) % 3;
    let o2 = (axis + 2) % 3;
    ((k & 1) << o1 | ((k >> 1) & 1) << o2, axis)
}

/// The edge joining two corners that differ along exactly one axis.
fn edge_between(c: usize, d: usize) -> usize {
    let axis = (c ^ d).trailing_zeros() as usize;
    let lower = c & d;
    let k = ((lower >> ((axis + 1) % 3)) & 1) | (((lower >> ((axis + 2) % 3)) & 1) << 1);
    4 * axis + k
}

/// The corner of face `f` at face coordinates `(du, dv)` along axes (axis+1, axis+2 mod 3).
pub(crate) const fn face_corner(f: usize, du: usize, dv: usize) -> usize {
    let axis = f / 2;
    let side = f % 2;
    side << axis | du << ((axis + 1) % 3) | dv << ((axis + 2) % 3)
}

/// Corners of face `f` in counter-clockwise order seen from outside the cube. For side 1 the
/// outward normal is +axis and (u, v) = (axis+1, axis+2) is right-handed about it; side 0 reverses.
fn face_corners_ccw(f: usize) -> [usize; 4] {
    let uv = if f % 2 == 1 { [(0, 0), (1, 0), (1, 1), (0, 1)] } else { [(0, 0), (0, 1), (1, 1), (1, 0)] };
    uv.map(|(du, dv)| face_corner(f, du, dv))
}

/// A face is ambiguous when its corner signs alternate around it (two diagonal inside corners).
fn face_is_ambiguous(case: u8, f: usize) -> bool {
    let inside = face_corners_ccw(f).map(|c| case >> c & 1 == 1);
    inside[0] == inside[2] && inside[1] == inside[3] && inside[0] != inside[1]
}

/// The asymptotic decider on one face: do the inside corners connect through the face?
/// `v` are the corner values at face coordinates (0,0), (1,0), (1,1), (0,1). The bilinear
/// interpolant's saddle value is (v00·v11 − v10·v01)/(v00 + v11 − v10 − v01); the inside corners
/// join when it is inside (< 0). Both cells sharing the face pass the values in this same order,
/// so they compute bit-identical answers.
pub(crate) fn faces_join_inside(v: [f32; 4]) -> bool {
    let [v00, v10, v11, v01] = v.map(f64::from);
    let saddle = (v00 * v11 - v10 * v01) / (v00 + v11 - v10 - v01);
    saddle < 0.0
}

/// The closed loops of crossed edges for `case`, with inside corners joined across face `f` where
/// `join_inside[f]` (read only on ambiguous faces). Each loop is ordered so that, on every face, its
/// segment runs with the inside region on the left seen from outside the cube; consecutive loop
/// entries share a face, so the orientation is consistent around the loop.
pub(crate) fn case_loops(case: u8, join_inside: [bool; 6]) -> Vec<Vec<u8>> {
    const NONE: u8 = u8::MAX;
    let inside = |c: usize| case >> c & 1 == 1;
    // next[e] = the crossing reached from crossing e along the face where e is a segment start.
    let mut next = [NONE; 12];
    for (f, &join) in join_inside.iter().enumerate() {
        let q = face_corners_ccw(f);
        let ambiguous = face_is_ambiguous(case, f);
        for i in 0..4 {
            // A segment starts where the CCW walk leaves the inside ...
            if !inside(q[i]) || inside(q[(i + 1) % 4]) {
                continue;
            }
            let start = edge_between(q[i], q[(i + 1) % 4]);
            let end = if ambiguous && !join {
                // ... and ends on the crossing just behind q[i]: that inside corner is cut off alone.
                edge_between(q[(i + 3) % 4], q[i])
            } else {
                // ... and ends at the first crossing back into the inside, going forward (on an
                // unambiguous face this is the only one; on an ambiguous face it isolates the
                // outside corner q[i+1], which joins the inside corners).
                let j = (1..4).find(|&j| !inside(q[(i + j) % 4]) && inside(q[(i + j + 1) % 4])).unwrap_or(1);
                edge_between(q[(i + j) % 4], q[(i + j + 1) % 4])
            };
            next[start] = end as u8;
        }
    }
    let mut loops = Vec::new();
    let mut used = [false; 12];
    for first in 0..12 {
        if next[first] == NONE || used[first] {
            continue;
        }
        let mut lp = Vec::new();
        let mut e = first;
        // Each crossed edge is a segment start on exactly one of its two faces, so the walk
        // returns to `first` within 12 steps; the bound only guards the loop.
        for _ in 0..12 {
            if used[e] || next[e] == NONE {
                break;
            }
            used[e] = true;
            lp.push(e as u8);
            e = next[e] as usize;
        }
        loops.push(lp);
    }
    loops
}

/// Does edge `e` lie on face `f`?
fn edge_on_face(e: usize, f: usize) -> bool {
    let (c, axis) = edge_lower_corner(e);
    let face_axis = f / 2;
    axis != face_axis && (c >> face_axis & 1) == f % 2
}

/// Code of a triangle corner that is not an edge vertex but the centre of loop `k` of the cell.
pub(crate) const CENTRE_CODE: u8 = 12;

/// Triangles for `case` with the given face resolutions; corners are edge numbers, or
/// `CENTRE_CODE + k` for the centre of the k-th loop in `centres`. Loops run with the inside on the
/// left, i.e. counter-clockwise seen from the inside, so triangles are emitted in reverse order:
/// counter-clockwise seen from outside, normals toward positive SDF.
///
/// A loop is fanned from an apex chosen so that no diagonal joins two vertices on a common cube
/// face: such a diagonal lies in the face itself, and the neighbouring cell could produce the same
/// one (an edge of four triangles). This only constrains loops that cross an ambiguous face twice;
/// when no apex qualifies, the loop is triangulated as a star around a new vertex at its centre, so
/// all its edges are face segments or spokes that belong to this cell alone.
pub(crate) fn case_triangles(case: u8, join_inside: [bool; 6]) -> (Vec<[u8; 3]>, Vec<Vec<u8>>) {
    let share_face = |a: u8, b: u8| (0..6).any(|f| edge_on_face(a as usize, f) && edge_on_face(b as usize, f));
    let mut tris = Vec::new();
    let mut centres = Vec::new();
    for lp in case_loops(case, join_inside) {
        let k = lp.len();
        // Apex r is valid when it shares no face with any loop vertex except its two neighbours.
        let apex = (0..k).find(|&r| (2..k.saturating_sub(1)).all(|d| !share_face(lp[r], lp[(r + d) % k])));
        match apex {
            Some(r) => {
                for j in 1..k.saturating_sub(1) {
                    tris.push([lp[r], lp[(r + j + 1) % k], lp[(r + j) % k]]);
                }
            }
            None => {
                let centre = CENTRE_CODE + centres.len() as u8;
                for j in 0..k {
                    tris.push([centre, lp[(j + 1) % k], lp[j]]);
                }
                centres.push(lp);
            }
        }
    }
    (tris, centres)
}

/// One resolution of one case: ranges into the table's flat arrays.
#[derive(Clone, Copy, Debug)]
struct Variant {
    tris: (u32, u32),
    /// Ranges into `loop_edges`, one per centre vertex.
    centres: (u32, u32),
}

/// All cases and all resolutions of their ambiguous faces, flattened.
pub(crate) struct CaseTable {
    /// Ambiguous faces of each case, in increasing face order.
    ambiguous: [Vec<u8>; 256],
    /// Index of each case's first variant in `variants`; variant `first + bits`, where bit j of
    /// `bits` says the inside joins across `ambiguous[case][j]`.
    first_variant: [usize; 256],
    variants: Vec<Variant>,
    /// Triangle corner codes (see [`case_triangles`]).
    tris: Vec<[u8; 3]>,
    /// `(start, len)` in `loop_edges` of each centre vertex's loop.
    centre_loops: Vec<(u32, u32)>,
    loop_edges: Vec<u8>,
}

impl CaseTable {
    fn build() -> Self {
        let mut ambiguous: [Vec<u8>; 256] = std::array::from_fn(|_| Vec::new());
        let mut first_variant = [0usize; 256];
        let mut table = Self {
            ambiguous: std::array::from_fn(|_| Vec::new()),
            first_variant: [0; 256],
            variants: Vec::new(),
            tris: Vec::new(),
            centre_loops: Vec::new(),
            loop_edges: Vec::new(),
        };
        for case in 0..=255u8 {
            let amb: Vec<u8> = (0..6).filter(|&f| face_is_ambiguous(case, f)).map(|f| f as u8).collect();
            first_variant[case as usize] = table.variants.len();
            for bits in 0..(1usize << amb.len()) {
                let mut join = [false; 6];
                for (j, &f) in amb.iter().enumerate() {
                    join[f as usize] = bits >> j & 1 == 1;
                }
                let (t, centres) = case_triangles(case, join);
                let variant = Variant {
                    tris: (table.tris.len() as u32, t.len() as u32),
                    centres: (table.centre_loops.len() as u32, centres.len() as u32),
                };
                table.tris.extend(t);
                for lp in centres {
                    table.centre_loops.push((table.loop_edges.len() as u32, lp.len() as u32));
                    table.loop_edges.extend(lp);
                }
                table.variants.push(variant);
            }
            ambiguous[case as usize] = amb;
        }
        table.ambiguous = ambiguous;
        table.first_variant = first_variant;
        table
    }

    /// Ambiguous faces of `case`.
    pub(crate) fn ambiguous_faces(&self, case: u8) -> &[u8] {
        &self.ambiguous[case as usize]
    }

    fn variant(&self, case: u8, bits: usize) -> Variant {
        self.variants[self.first_variant[case as usize] + bits]
    }

    /// Triangles of `case` under the resolution `bits` (bit j for `ambiguous_faces(case)[j]`).
    pub(crate) fn triangles(&self, case: u8, bits: usize) -> &[[u8; 3]] {
        let (start, count) = self.variant(case, bits).tris;
        &self.tris[start as usize..(start + count) as usize]
    }

    /// Loops whose centres are extra vertices of `case` under `bits`: centre k is the mean of the
    /// vertices on the edges of the k-th loop.
    pub(crate) fn centre_loops(&self, case: u8, bits: usize) -> impl Iterator<Item = &[u8]> {
        let (start, count) = self.variant(case, bits).centres;
        self.centre_loops[start as usize..(start + count) as usize]
            .iter()
            .map(|&(s, n)| &self.loop_edges[s as usize..(s + n) as usize])
    }

    /// Number of (case, resolution) variants in the table.
    #[cfg(test)]
    pub(crate) fn num_variants(&self) -> usize {
        self.variants.len()
    }
}

/// The table, built once on first use (a few thousand small entries).
pub(crate) fn case_table() -> &'static CaseTable {
    static TABLE: OnceLock<CaseTable> = OnceLock::new();
    TABLE.get_or_init(CaseTable::build)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn edge_midpoint(e: u8) -> [f64; 3] {
        let (c, axis) = edge_lower_corner(e as usize);
        let mut p = corner_offset(c).map(|x| x as f64);
        p[axis] += 0.5;
        p
    }

    fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
        [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
    }

    fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    }

    #[test]
    fn edge_numbering_is_a_bijection_onto_cube_edges() {
        let mut seen = std::collections::HashSet::new();
        for e in 0..12 {
            let (c, axis) = edge_lower_corner(e);
            assert_eq!(c >> axis & 1, 0, "lower corner of edge {e}");
            assert_eq!(edge_between(c, c | 1 << axis), e);
            assert_eq!(edge_between(c | 1 << axis, c), e);
            seen.insert((c, axis));
        }
        assert_eq!(seen.len(), 12);
    }

    #[test]
    fn face_corners_are_counter_clockwise_from_outside() {
        for f in 0..6 {
            let q = face_corners_ccw(f).map(|c| corner_offset(c).map(|x| x as f64));
            let n = cross(sub(q[1], q[0]), sub(q[2], q[0]));
            let axis = f / 2;
            let outward = if f % 2 == 1 { 1.0 } else { -1.0 };
            assert_eq!(n[axis], outward, "face {f}");
        }
    }

    /// Hand case: only corner 0 inside gives one triangle on edges 0 (x), 4 (y), 8 (z), whose
    /// normal points away from corner 0, toward the outside corners.
    #[test]
    fn single_inside_corner_is_one_outward_triangle() {
        let (t, centres) = case_triangles(0b0000_0001, [false; 6]);
        assert!(centres.is_empty());
        assert_eq!(t.len(), 1);
        let mut sorted = t[0];
        sorted.sort();
        assert_eq!(sorted, [0, 4, 8]);
        let [a, b, c] = t[0].map(edge_midpoint);
        let n = cross(sub(b, a), sub(c, a));
        assert!(n.iter().all(|&x| x > 0.0), "normal {n:?} must point toward (1,1,1)");
    }

    /// Hand case: corners 0 and 1 inside (the x-edge at y = z = 0) give a quad over edges 4, 5, 8, 9.
    #[test]
    fn inside_edge_is_a_quad() {
        let (t, _) = case_triangles(0b0000_0011, [false; 6]);
        assert_eq!(t.len(), 2);
        let mut edges: Vec<u8> = t.iter().flatten().copied().collect();
        edges.sort();
        edges.dedup();
        assert_eq!(edges, vec![4, 6, 8, 9]);
        for tri in &t {
            let [a, b, c] = tri.map(edge_midpoint);
            let n = cross(sub(b, a), sub(c, a));
            assert!(n[1] > 0.0 && n[2] > 0.0 && n[0].abs() < 1e-12, "normal {n:?}");
        }
    }

    /// Every case and every resolution uses each crossed edge in exactly one loop, and nothing else.
    #[test]
    fn loops_cover_each_crossed_edge_once() {
        for case in 0..=255u8 {
            let amb: Vec<usize> = (0..6).filter(|&f| face_is_ambiguous(case, f)).collect();
            for bits in 0..(1usize << amb.len()) {
                let mut join = [false; 6];
                for (j, &f) in amb.iter().enumerate() {
                    join[f] = bits >> j & 1 == 1;
                }
                let mut got: Vec<u8> = case_loops(case, join).concat();
                got.sort();
                let want: Vec<u8> = (0..12u8)
                    .filter(|&e| {
                        let (c, axis) = edge_lower_corner(e as usize);
                        (case >> c & 1) != (case >> (c | 1 << axis) & 1)
                    })
                    .collect();
                assert_eq!(got, want, "case {case:#010b} bits {bits}");
                assert!(case_loops(case, join).iter().all(|l| l.len() >= 3));
            }
        }
    }

    /// Complementing a case swaps inside and outside: the same loops with the winding reversed,
    /// provided the ambiguous faces are resolved the opposite way (joined inside ↔ joined outside).
    #[test]
    fn complement_reverses_winding() {
        for case in 0..=255u8 {
            let join = [true, false, true, true, false, false];
            let flipped = join.map(|b| !b);
            let mut a: Vec<Vec<u8>> = case_loops(case, join).into_iter().map(canonical_cycle).collect();
            let mut b: Vec<Vec<u8>> = case_loops(!case, flipped)
                .into_iter()
                .map(|mut l| {
                    l.reverse();
                    canonical_cycle(l)
                })
                .collect();
            a.sort();
            b.sort();
            assert_eq!(a, b, "case {case:#010b}");
        }
    }

    fn canonical_cycle(l: Vec<u8>) -> Vec<u8> {
        let k = l.iter().enumerate().min_by_key(|(_, e)| **e).map(|(i, _)| i).unwrap_or(0);
        l[k..].iter().chain(l[..k].iter()).copied().collect()
    }

    /// The manifold guarantee across cells: an edge between two vertices that lie on a common cube
    /// face (and so could be produced by the neighbour too) is always one of that face's contour
    /// segments, never an interior diagonal.
    #[test]
    fn interior_edges_never_lie_in_a_face() {
        let mut n_star = 0;
        for case in 0..=255u8 {
            let amb: Vec<usize> = (0..6).filter(|&f| face_is_ambiguous(case, f)).collect();
            for bits in 0..(1usize << amb.len()) {
                let mut join = [false; 6];
                for (j, &f) in amb.iter().enumerate() {
                    join[f] = bits >> j & 1 == 1;
                }
                let mut segments = std::collections::HashSet::new();
                for lp in case_loops(case, join) {
                    for j in 0..lp.len() {
                        let (a, b) = (lp[j], lp[(j + 1) % lp.len()]);
                        segments.insert((a.min(b), a.max(b)));
                    }
                }
                let (tris, centres) = case_triangles(case, join);
                n_star += centres.len();
                // A disc per loop: L − 2 triangles for a fan, L for a star.
                let loops = case_loops(case, join);
                let want = loops.iter().map(|l| l.len() - 2).sum::<usize>() + 2 * centres.len();
                assert_eq!(tris.len(), want, "case {case:#010b} bits {bits}");
                for t in &tris {
                    for k in 0..3 {
                        let (a, b) = (t[k], t[(k + 1) % 3]);
                        if a >= CENTRE_CODE || b >= CENTRE_CODE || segments.contains(&(a.min(b), a.max(b))) {
                            continue;
                        }
                        let common = (0..6).find(|&f| edge_on_face(a as usize, f) && edge_on_face(b as usize, f));
                        assert_eq!(common, None, "case {case:#010b} bits {bits}: diagonal {a}-{b} lies in a face");
                    }
                }
            }
        }
        // Some loops need a centre vertex (the checkerboard cases); the test must see them.
        assert!(n_star > 0);
    }

    #[test]
    fn table_matches_direct_derivation() {
        let table = case_table();
        assert_eq!(table.triangles(0, 0).len(), 0);
        assert_eq!(table.triangles(255, 0).len(), 0);
        // The checkerboard case has all six faces ambiguous.
        assert_eq!(table.ambiguous_faces(0b1001_0110).len(), 6);
        let mut n = 0;
        for case in 0..=255u8 {
            let amb = table.ambiguous_faces(case);
            for bits in 0..(1usize << amb.len()) {
                let mut join = [false; 6];
                for (j, &f) in amb.iter().enumerate() {
                    join[f as usize] = bits >> j & 1 == 1;
                }
                let (tris, centres) = case_triangles(case, join);
                assert_eq!(table.triangles(case, bits), tris.as_slice());
                assert_eq!(table.centre_loops(case, bits).map(|l| l.to_vec()).collect::<Vec<_>>(), centres);
                n += 1;
            }
        }
        assert_eq!(n, table.num_variants());
    }

    #[test]
    fn decider_by_hand() {
        // Inside corners (0,0) and (1,1) at −1, outside at +1: saddle 0 → not joined.
        assert!(!faces_join_inside([-1.0, 1.0, -1.0, 1.0]));
        // Strong inside corners: saddle (9 − 1)/(−6 − 2) = −1 → joined.
        assert!(faces_join_inside([-3.0, 1.0, -3.0, 1.0]));
        // Strong outside corners: saddle (1 − 9)/(−2 − 6) = 1 → separated.
        assert!(!faces_join_inside([-1.0, 3.0, -1.0, 3.0]));
        // Symmetric under the quad's symmetries (the neighbour sees the same values in the same order).
        assert!(faces_join_inside([1.0, -3.0, 1.0, -3.0]));
    }
}
