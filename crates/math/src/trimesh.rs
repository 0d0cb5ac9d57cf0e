//! Indexed triangle mesh with optional per-vertex colour: the value that flows from mesh
//! extraction to evaluation, and the input of the synthetic renderer.

use crate::{Aabb, Vec3};

/// A triangle mesh in metres.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TriMesh {
    /// Vertex positions.
    pub positions: Vec<[f32; 3]>,
    /// Per-vertex RGB colours; empty, or one per vertex.
    pub colors: Vec<[u8; 3]>,
    /// Triangles as vertex indices, counter-clockwise seen from outside (normals point out).
    pub faces: Vec<[u32; 3]>,
}

/// What is wrong with a mesh, found by [`TriMesh::validate`].
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum MeshDefect {
    /// A vertex has a NaN or infinite coordinate.
    #[error("vertex {0} has a non-finite coordinate")]
    NonFiniteVertex(usize),
    /// A face points past the vertex array.
    #[error("face {face} refers to vertex {index}, but there are only {n_vertices} vertices")]
    IndexOutOfRange { face: usize, index: u32, n_vertices: usize },
    /// Colour array of the wrong length.
    #[error("{colors} colours for {vertices} vertices")]
    ColorCount { colors: usize, vertices: usize },
}

impl TriMesh {
    /// Number of vertices.
    pub fn num_vertices(&self) -> usize {
        self.positions.len()
    }

    /// Number of faces.
    pub fn num_faces(&self) -> usize {
        self.faces.len()
    }

    /// Checks indices, finiteness and colour count.
    pub fn validate(&self) -> Result<(), MeshDefect> {
        if let Some(i) = self.positions.iter().position(|p| p.iter().any(|x| !x.is_finite())) {
            return Err(MeshDefect::NonFiniteVertex(i));
        }
        let n = self.positions.len();
        for (f, face) in self.faces.iter().enumerate() {
            if let Some(&index) = face.iter().find(|&&i| i as usize >= n) {
                return Err(MeshDefect::IndexOutOfRange { face: f, index, n_vertices: n });
            }
        }
        if !self.colors.is_empty() && self.colors.len() != n {
            return Err(MeshDefect::ColorCount { colors: self.colors.len(), vertices: n });
        }
        Ok(())
    }

    /// Vertex position as f64.
    pub fn vertex(&self, i: usize) -> Vec3 {
        let p = self.positions[i];
        Vec3::new(p[0] as f64, p[1] as f64, p[2] as f64)
    }

    /// The three corners of face `f`.
    pub fn triangle(&self, f: usize) -> [Vec3; 3] {
        let [a, b, c] = self.faces[f];
        [self.vertex(a as usize), self.vertex(b as usize), self.vertex(c as usize)]
    }

    /// Area of face `f` in m².
    pub fn face_area(&self, f: usize) -> f64 {
        let [a, b, c] = self.triangle(f);
        0.5 * (b - a).cross(&(c - a)).norm()
    }

    /// Total surface area in m².
    pub fn area(&self) -> f64 {
        (0..self.faces.len()).map(|f| self.face_area(f)).sum()
    }

    /// Bounding box of the vertices.
    pub fn bounds(&self) -> Aabb {
        let mut b = Aabb::empty();
        for i in 0..self.positions.len() {
            b.grow(&self.vertex(i));
        }
        b
    }

    /// Appends another mesh (indices shifted). Colours are kept only if both meshes have them.
    pub fn append(&mut self, other: &TriMesh) {
        let offset = self.positions.len() as u32;
        let keep_colors = (self.colors.len() == self.positions.len()) && other.colors.len() == other.positions.len();
        self.positions.extend_from_slice(&other.positions);
        if keep_colors {
            self.colors.extend_from_slice(&other.colors);
        } else {
            self.colors.clear();
        }
        self.faces.extend(other.faces.iter().map(|f| [f[0] + offset, f[1] + offset, f[2] + offset]));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unit_square() -> TriMesh {
        TriMesh {
            positions: vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0]],
            colors: vec![],
            faces: vec![[0, 1, 2], [0, 2, 3]],
        }
    }

    #[test]
    fn area_and_validation() {
        let m = unit_square();
        assert!((m.area() - 1.0).abs() < 1e-12);
        assert!(m.validate().is_ok());
        let mut bad = m.clone();
        bad.faces.push([0, 1, 9]);
        assert!(matches!(bad.validate(), Err(MeshDefect::IndexOutOfRange { index: 9, .. })));
        let mut nan = m.clone();
        nan.positions[2][1] = f32::NAN;
        assert_eq!(nan.validate(), Err(MeshDefect::NonFiniteVertex(2)));
        let mut two = m.clone();
        two.append(&m);
        assert_eq!(two.num_faces(), 4);
        assert_eq!(two.faces[3], [4, 6, 7]);
    }
}
