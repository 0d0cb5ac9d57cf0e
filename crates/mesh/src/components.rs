//! Dropping a mesh's small connected components (docs/model.md §Meshing): the specks of surface
//! that marching cubes finds where the field crosses zero in small isolated pockets, away from any
//! surface it learned. Two faces are connected when they share a vertex; marching cubes shares the
//! vertex on each grid edge between the cells around it, so a learned surface is one large
//! component and a speck is a small one.

use s3slam_math::TriMesh;

/// Union-find over vertex indices, with path halving; the root of a set is its smallest index, so
/// the partition and its labels do not depend on the order faces are joined in.
struct Components {
    parent: Vec<u32>,
}

impl Components {
    fn new(n: usize) -> Self {
        Self { parent: (0..n as u32).collect() }
    }

    fn root(&mut self, mut i: u32) -> u32 {
        while self.parent[i as usize] != i {
            let grand = self.parent[self.parent[i as usize] as usize];
            self.parent[i as usize] = grand;
            i = grand;
        }
        i
    }

    fn join(&mut self, a: u32, b: u32) {
        let (ra, rb) = (self.root(a), self.root(b));
        if ra != rb {
            let (lo, hi) = if ra < rb { (ra, rb) } else { (rb, ra) };
            self.parent[hi as usize] = lo;
        }
    }
}

/// Drops from `mesh`, in place, the connected components whose area is under `min_area_m2` and none
/// of whose vertices is `anchored` (for instance, near a surface some frame measured), and the
/// vertices no face uses any more; returns the number of faces removed. Vertex and face order are
/// kept, so the result is deterministic. `min_area_m2 <= 0` keeps every face. In place because the
/// final mesh of a large scene is the run's largest allocation: beside the mesh this holds 13 bytes
/// per vertex. The caller checks the mesh's indices (marching cubes' output is valid).
pub fn drop_small_components(
    mesh: &mut TriMesh,
    min_area_m2: f64,
    anchored: Option<&dyn Fn([f32; 3]) -> bool>,
) -> usize {
    if min_area_m2.is_nan() || min_area_m2 <= 0.0 || mesh.faces.is_empty() {
        return 0;
    }
    let mut sets = Components::new(mesh.positions.len());
    for &[a, b, c] in &mesh.faces {
        sets.join(a, b);
        sets.join(a, c);
    }
    // Each component's area, at its root, summed in face order so the totals are the same on every run.
    let mut component_area = vec![0.0f64; mesh.positions.len()];
    for f in &mesh.faces {
        let [a, b, c] = f.map(|i| mesh.vertex(i as usize));
        component_area[sets.root(f[0]) as usize] += 0.5 * (b - a).cross(&(c - a)).norm();
    }
    // A small component stays when one of its vertices is anchored; each is asked until one is.
    let mut stays = vec![false; mesh.positions.len()];
    if let Some(anchored) = anchored {
        for (i, p) in mesh.positions.iter().enumerate() {
            let r = sets.root(i as u32) as usize;
            if component_area[r] < min_area_m2 && !stays[r] && anchored(*p) {
                stays[r] = true;
            }
        }
    }
    let before = mesh.faces.len();
    mesh.faces.retain(|f| {
        let r = sets.root(f[0]) as usize;
        component_area[r] >= min_area_m2 || stays[r]
    });
    drop((component_area, stays));
    let removed = before - mesh.faces.len();
    if removed > 0 {
        // The union-find's array becomes the vertices' new numbers.
        crate::carve::drop_unused_vertices(mesh, sets.parent);
    }
    removed
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// An axis-aligned square of two faces, `side` long, in the plane z = `z`, with its own vertices.
    fn square(mesh: &mut TriMesh, x0: f32, z: f32, side: f32) {
        let base = mesh.positions.len() as u32;
        mesh.positions.extend([[x0, 0.0, z], [x0 + side, 0.0, z], [x0 + side, side, z], [x0, side, z]]);
        mesh.faces.extend([[base, base + 1, base + 2], [base, base + 2, base + 3]]);
    }

    /// A strip of `n` unit squares sharing edges (one component of area `n`).
    fn strip(mesh: &mut TriMesh, n: u32, z: f32) {
        let base = mesh.positions.len() as u32;
        for i in 0..=n {
            mesh.positions.extend([[i as f32, 0.0, z], [i as f32, 1.0, z]]);
        }
        for i in 0..n {
            let (a, b, c, d) = (base + 2 * i, base + 2 * i + 2, base + 2 * i + 3, base + 2 * i + 1);
            mesh.faces.extend([[a, b, c], [a, c, d]]);
        }
    }

    #[test]
    fn drops_components_under_the_area_and_keeps_the_rest_in_order() {
        let mut mesh = TriMesh::default();
        square(&mut mesh, 10.0, 0.0, 0.5); // area 0.25: goes
        strip(&mut mesh, 3, 1.0); // area 3: stays
        square(&mut mesh, 20.0, 2.0, 1.5); // area 2.25: stays
        square(&mut mesh, 30.0, 3.0, 0.9); // area 0.81: goes
        mesh.colors = (0..mesh.positions.len()).map(|i| [i as u8, 0, 0]).collect();
        let mut out = mesh.clone();
        let removed = drop_small_components(&mut out, 1.0, None);
        assert_eq!(removed, 4);
        assert_eq!(out.faces.len(), mesh.faces.len() - 4);
        out.validate().unwrap();
        // The strip's 8 vertices and the big square's 4, renumbered in their old order.
        assert_eq!(out.positions.len(), 12);
        assert_eq!(out.positions[0], [0.0, 0.0, 1.0]);
        assert_eq!(out.positions[8], [20.0, 0.0, 2.0]);
        assert_eq!(out.colors[0], [4, 0, 0]);
        // Faces keep their order: the strip's six, then the big square's two.
        assert_eq!(out.faces[6], [8, 9, 10]);
        // A component exactly at the limit stays; no limit keeps everything.
        assert_eq!(drop_small_components(&mut mesh.clone(), 2.25, None), 4);
        for no_limit in [0.0, -1.0, f64::NAN] {
            let mut same = mesh.clone();
            assert_eq!(drop_small_components(&mut same, no_limit, None), 0);
            assert_eq!(same, mesh);
        }
        // Nothing small: the mesh stays as it was.
        let mut same = mesh.clone();
        drop_small_components(&mut same, 0.2, None);
        assert_eq!(same, mesh);
    }

    #[test]
    fn faces_sharing_only_a_vertex_are_one_component() {
        // Two triangles of area 0.5 each meeting at vertex 0: together 1.0, at the limit.
        let mesh = TriMesh {
            positions: vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]],
            colors: vec![],
            faces: vec![[0, 1, 2], [0, 3, 4]],
        };
        assert_eq!(drop_small_components(&mut mesh.clone(), 1.0, None), 0);
        let mut gone = mesh.clone();
        assert_eq!(drop_small_components(&mut gone, 1.01, None), 2);
        assert!(gone.faces.is_empty() && gone.positions.is_empty());
    }

    #[test]
    fn what_goes_does_not_depend_on_face_order() {
        let mut mesh = TriMesh::default();
        strip(&mut mesh, 5, 0.0);
        square(&mut mesh, 10.0, 0.0, 0.2);
        strip(&mut mesh, 2, 1.0);
        let mut forward = mesh.clone();
        assert_eq!(drop_small_components(&mut forward, 1.0, None), 2);
        let mut reversed = mesh.clone();
        reversed.faces.reverse();
        assert_eq!(drop_small_components(&mut reversed, 1.0, None), 2);
        reversed.faces.reverse();
        assert_eq!(forward, reversed);
    }

    #[test]
    fn an_anchored_vertex_keeps_its_small_component() {
        let mut mesh = TriMesh::default();
        square(&mut mesh, 10.0, 0.0, 0.5); // small, one vertex at x = 10.5 anchored: stays
        square(&mut mesh, 20.0, 0.0, 0.5); // small, not anchored: goes
        strip(&mut mesh, 3, 1.0); // large: stays whatever the anchor says
        let anchor = |p: [f32; 3]| p[0] == 10.5 && p[1] == 0.0;
        let mut out = mesh.clone();
        assert_eq!(drop_small_components(&mut out, 1.0, Some(&anchor)), 2);
        assert_eq!(out.faces.len(), 8);
        assert_eq!(out.positions[..4], mesh.positions[..4]);
        let nowhere = |_: [f32; 3]| false;
        assert_eq!(drop_small_components(&mut mesh.clone(), 1.0, Some(&nowhere)), 4);
    }
}
