//! BVH ray casting of triangle meshes (placeholder).
