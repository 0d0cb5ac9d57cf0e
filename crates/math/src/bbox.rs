//! Axis-aligned bounding box: the scene box of the tri-plane (docs/model.md §Scene box).

use crate::Vec3;

/// An axis-aligned box `[min, max]`, in metres.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Aabb {
    /// Lower corner.
    pub min: Vec3,
    /// Upper corner.
    pub max: Vec3,
}

impl Aabb {
    /// From corners (no ordering check; see [`Aabb::is_valid`]).
    pub fn new(min: Vec3, max: Vec3) -> Self {
        Self { min, max }
    }

    /// A cube of side `side` centred on `center`.
    pub fn cube(center: Vec3, side: f64) -> Self {
        let h = Vec3::repeat(0.5 * side);
        Self { min: center - h, max: center + h }
    }

    /// The empty box, ready to grow.
    pub fn empty() -> Self {
        Self { min: Vec3::repeat(f64::INFINITY), max: Vec3::repeat(f64::NEG_INFINITY) }
    }

    /// Grows the box to contain `p` (non-finite points are ignored).
    pub fn grow(&mut self, p: &Vec3) {
        if p.iter().all(|x| x.is_finite()) {
            self.min = self.min.inf(p);
            self.max = self.max.sup(p);
        }
    }

    /// Finite, and min ≤ max on every axis.
    pub fn is_valid(&self) -> bool {
        self.min.iter().chain(self.max.iter()).all(|x| x.is_finite()) && (0..3).all(|i| self.min[i] <= self.max[i])
    }

    /// Extent along each axis.
    pub fn size(&self) -> Vec3 {
        self.max - self.min
    }

    /// The largest side; points are normalised by it so cells are square (docs/model.md §Scene box).
    pub fn largest_side(&self) -> f64 {
        self.size().max()
    }

    /// Centre.
    pub fn center(&self) -> Vec3 {
        (self.min + self.max) * 0.5
    }

    /// Closed containment test.
    pub fn contains(&self, p: &Vec3) -> bool {
        (0..3).all(|i| p[i] >= self.min[i] && p[i] <= self.max[i])
    }

    /// Enlarged by `margin` on every side.
    pub fn padded(&self, margin: f64) -> Self {
        Self { min: self.min - Vec3::repeat(margin), max: self.max + Vec3::repeat(margin) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grow_and_query() {
        let mut b = Aabb::empty();
        assert!(!b.is_valid());
        b.grow(&Vec3::new(1.0, 2.0, 3.0));
        b.grow(&Vec3::new(-1.0, 0.0, 5.0));
        b.grow(&Vec3::new(f64::NAN, 0.0, 0.0));
        assert!(b.is_valid());
        assert_eq!(b.size(), Vec3::new(2.0, 2.0, 2.0));
        assert_eq!(b.center(), Vec3::new(0.0, 1.0, 4.0));
        assert!(b.contains(&Vec3::new(0.0, 1.0, 4.0)));
        assert!(!b.contains(&Vec3::new(0.0, 1.0, 6.0)));
        let c = Aabb::cube(Vec3::zeros(), 12.0);
        assert_eq!(c.largest_side(), 12.0);
    }
}
