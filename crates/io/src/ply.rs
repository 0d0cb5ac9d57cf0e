//! PLY mesh I/O (docs/formats.md §PLY): reads ASCII and binary (both endians) PLY
//! with float/double positions, optional RGB colours and polygon faces (fan-triangulated); writes
//! binary little-endian PLY with float xyz, uchar rgb and uchar-count int faces.
//!
//! Properties and elements the mesh does not use are skipped by their declared type, so files with
//! normals, texture coordinates, alpha or extra elements read fine.

use crate::IoError;
use s3slam_math::TriMesh;
use std::io::Write;
use std::path::Path;

/// A PLY scalar type.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum ScalarType {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl ScalarType {
    fn parse(name: &str) -> Option<Self> {
        Some(match name {
            "char" | "int8" => Self::I8,
            "uchar" | "uint8" => Self::U8,
            "short" | "int16" => Self::I16,
            "ushort" | "uint16" => Self::U16,
            "int" | "int32" => Self::I32,
            "uint" | "uint32" => Self::U32,
            "float" | "float32" => Self::F32,
            "double" | "float64" => Self::F64,
            _ => return None,
        })
    }

    fn size(self) -> usize {
        match self {
            Self::I8 | Self::U8 => 1,
            Self::I16 | Self::U16 => 2,
            Self::I32 | Self::U32 | Self::F32 => 4,
            Self::F64 => 8,
        }
    }

    fn is_float(self) -> bool {
        matches!(self, Self::F32 | Self::F64)
    }
}

/// A property: a scalar, or a list with a count type and an item type.
#[derive(Clone, Debug)]
enum PropKind {
    Scalar(ScalarType),
    List { count: ScalarType, item: ScalarType },
}

#[derive(Clone, Debug)]
struct Property {
    name: String,
    kind: PropKind,
}

#[derive(Clone, Debug)]
struct Element {
    name: String,
    count: usize,
    props: Vec<Property>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Encoding {
    Ascii,
    BinaryLittle,
    BinaryBig,
}

struct Header {
    encoding: Encoding,
    elements: Vec<Element>,
    /// Byte offset of the first byte after `end_header\n`.
    body_start: usize,
}

fn ply_err(path: &Path, msg: impl Into<String>) -> IoError {
    IoError::Ply { path: path.to_path_buf(), msg: msg.into() }
}

/// Parses the header. PLY headers are ASCII, one declaration per line, ending in `end_header`.
fn parse_header(path: &Path, bytes: &[u8]) -> Result<Header, IoError> {
    let mut pos = 0;
    let mut line_no = 0;
    let mut encoding = None;
    let mut elements: Vec<Element> = Vec::new();
    loop {
        let rest = &bytes[pos..];
        let Some(nl) = rest.iter().position(|&b| b == b'\n') else {
            return Err(ply_err(path, "header has no `end_header` line (truncated or not a PLY file)"));
        };
        let raw = &rest[..nl];
        pos += nl + 1;
        line_no += 1;
        let line = std::str::from_utf8(raw)
            .map_err(|_| ply_err(path, format!("header line {line_no} is not text")))?
            .trim_end_matches('\r')
            .trim();
        if line_no == 1 {
            if line != "ply" {
                return Err(ply_err(path, "not a PLY file (first line is not `ply`)"));
            }
            continue;
        }
        let words: Vec<&str> = line.split_whitespace().collect();
        match words.as_slice() {
            [] => {}
            ["comment", ..] | ["obj_info", ..] => {}
            ["format", fmt, version] => {
                if *version != "1.0" {
                    return Err(ply_err(path, format!("unsupported PLY version `{version}`")));
                }
                encoding = Some(match *fmt {
                    "ascii" => Encoding::Ascii,
                    "binary_little_endian" => Encoding::BinaryLittle,
                    "binary_big_endian" => Encoding::BinaryBig,
                    other => return Err(ply_err(path, format!("unsupported format `{other}`"))),
                });
            }
            ["element", name, count] => {
                let count = count
                    .parse::<usize>()
                    .map_err(|_| ply_err(path, format!("header line {line_no}: bad element count `{count}`")))?;
                elements.push(Element { name: (*name).to_string(), count, props: Vec::new() });
            }
            ["property", "list", count_t, item_t, name] => {
                let count = ScalarType::parse(count_t)
                    .ok_or_else(|| ply_err(path, format!("header line {line_no}: unknown type `{count_t}`")))?;
                let item = ScalarType::parse(item_t)
                    .ok_or_else(|| ply_err(path, format!("header line {line_no}: unknown type `{item_t}`")))?;
                if count.is_float() {
                    return Err(ply_err(
                        path,
                        format!("header line {line_no}: list count type must be an integer, got `{count_t}`"),
                    ));
                }
                let el = elements
                    .last_mut()
                    .ok_or_else(|| ply_err(path, format!("header line {line_no}: property before any element")))?;
                el.props.push(Property { name: (*name).to_string(), kind: PropKind::List { count, item } });
            }
            ["property", t, name] => {
                let t = ScalarType::parse(t)
                    .ok_or_else(|| ply_err(path, format!("header line {line_no}: unknown type `{t}`")))?;
                let el = elements
                    .last_mut()
                    .ok_or_else(|| ply_err(path, format!("header line {line_no}: property before any element")))?;
                el.props.push(Property { name: (*name).to_string(), kind: PropKind::Scalar(t) });
            }
            ["end_header"] => break,
            _ => return Err(ply_err(path, format!("header line {line_no}: cannot parse `{line}`"))),
        }
    }
    let encoding = encoding.ok_or_else(|| ply_err(path, "header has no `format` line"))?;
    Ok(Header { encoding, elements, body_start: pos })
}

/// A stream of numeric values in the body, in declaration order.
trait ValueSource {
    /// Reads one value of type `t` as f64 (exact for every PLY integer type).
    fn read(&mut self, t: ScalarType) -> Result<f64, String>;
    /// Bytes of the body not yet consumed.
    fn remaining(&self) -> usize;
    /// The fewest bytes one record of `el` can take in this encoding.
    fn min_record_bytes(&self, el: &Element) -> usize;
    /// Skips `n` values of type `t`.
    fn skip(&mut self, t: ScalarType, n: usize) -> Result<(), String> {
        for _ in 0..n {
            self.read(t)?;
        }
        Ok(())
    }
}

struct BinarySource<'a> {
    bytes: &'a [u8],
    pos: usize,
    big_endian: bool,
}

impl BinarySource<'_> {
    fn take<const N: usize>(&mut self) -> Result<[u8; N], String> {
        let end = self.pos + N;
        let slice = self.bytes.get(self.pos..end).ok_or_else(|| "unexpected end of file".to_string())?;
        self.pos = end;
        let mut a = [0u8; N];
        a.copy_from_slice(slice);
        if self.big_endian {
            a.reverse();
        }
        Ok(a)
    }
}

impl ValueSource for BinarySource<'_> {
    fn read(&mut self, t: ScalarType) -> Result<f64, String> {
        // `take` returns little-endian byte order whatever the file's order.
        Ok(match t {
            ScalarType::I8 => i8::from_le_bytes(self.take()?) as f64,
            ScalarType::U8 => u8::from_le_bytes(self.take()?) as f64,
            ScalarType::I16 => i16::from_le_bytes(self.take()?) as f64,
            ScalarType::U16 => u16::from_le_bytes(self.take()?) as f64,
            ScalarType::I32 => i32::from_le_bytes(self.take()?) as f64,
            ScalarType::U32 => u32::from_le_bytes(self.take()?) as f64,
            ScalarType::F32 => f32::from_le_bytes(self.take()?) as f64,
            ScalarType::F64 => f64::from_le_bytes(self.take()?),
        })
    }

    fn remaining(&self) -> usize {
        self.bytes.len() - self.pos
    }

    fn min_record_bytes(&self, el: &Element) -> usize {
        // A list can be empty, but its count is always there.
        el.props
            .iter()
            .map(|p| match p.kind {
                PropKind::Scalar(t) => t.size(),
                PropKind::List { count, .. } => count.size(),
            })
            .sum()
    }

    fn skip(&mut self, t: ScalarType, n: usize) -> Result<(), String> {
        let end = n
            .checked_mul(t.size())
            .and_then(|len| self.pos.checked_add(len))
            .filter(|&end| end <= self.bytes.len())
            .ok_or_else(|| "unexpected end of file".to_string())?;
        self.pos = end;
        Ok(())
    }
}

/// Whitespace-separated tokens of an ASCII body, with the position kept so that the bytes left are known.
struct AsciiSource<'a> {
    text: &'a str,
    pos: usize,
}

impl<'a> AsciiSource<'a> {
    fn next_token(&mut self) -> Option<&'a str> {
        let bytes = self.text.as_bytes();
        let start = self.pos + bytes[self.pos..].iter().position(|b| !b.is_ascii_whitespace())?;
        let len = bytes[start..].iter().position(|b| b.is_ascii_whitespace()).unwrap_or(bytes.len() - start);
        self.pos = start + len;
        // Token boundaries are ASCII bytes, so they are char boundaries.
        self.text.get(start..start + len)
    }
}

impl ValueSource for AsciiSource<'_> {
    fn remaining(&self) -> usize {
        self.text.len() - self.pos
    }

    fn min_record_bytes(&self, el: &Element) -> usize {
        // Every property, a list's count included, is at least one character and one separator
        // (the last one of the file may lack its separator).
        (2 * el.props.len()).saturating_sub(1)
    }

    fn read(&mut self, t: ScalarType) -> Result<f64, String> {
        let tok = self.next_token().ok_or_else(|| "unexpected end of file".to_string())?;
        let bad = || format!("cannot parse `{tok}` as {t:?}");
        if t.is_float() {
            tok.parse::<f64>().map_err(|_| bad())
        } else {
            let v = tok.parse::<i64>().map_err(|_| bad())?;
            let (lo, hi) = match t {
                ScalarType::I8 => (i8::MIN as i64, i8::MAX as i64),
                ScalarType::U8 => (0, u8::MAX as i64),
                ScalarType::I16 => (i16::MIN as i64, i16::MAX as i64),
                ScalarType::U16 => (0, u16::MAX as i64),
                ScalarType::I32 => (i32::MIN as i64, i32::MAX as i64),
                _ => (0, u32::MAX as i64),
            };
            if v < lo || v > hi {
                return Err(format!("value {v} out of range for {t:?}"));
            }
            Ok(v as f64)
        }
    }
}

/// Where each mesh attribute sits among a vertex record's properties.
struct VertexLayout {
    xyz: [usize; 3],
    rgb: Option<([usize; 3], ScalarType)>,
}

fn vertex_layout(path: &Path, el: &Element) -> Result<VertexLayout, IoError> {
    let find = |name: &str| -> Result<Option<(usize, ScalarType)>, IoError> {
        match el.props.iter().position(|p| p.name == name) {
            None => Ok(None),
            Some(i) => match el.props[i].kind {
                PropKind::Scalar(t) => Ok(Some((i, t))),
                PropKind::List { .. } => {
                    Err(ply_err(path, format!("vertex property `{name}` is a list; expected a scalar")))
                }
            },
        }
    };
    let mut xyz = [0; 3];
    for (k, name) in ["x", "y", "z"].iter().enumerate() {
        let (i, t) = find(name)?.ok_or_else(|| ply_err(path, format!("vertex element has no `{name}` property")))?;
        if !t.is_float() {
            return Err(ply_err(
                path,
                format!("unsupported type {t:?} for vertex `{name}` (float or double expected)"),
            ));
        }
        xyz[k] = i;
    }
    let colours = [find("red")?, find("green")?, find("blue")?];
    let rgb = match colours {
        [None, None, None] => None,
        [Some((r, tr)), Some((g, tg)), Some((b, tb))] => {
            if tr != tg || tr != tb {
                return Err(ply_err(path, "vertex colours red/green/blue have different types"));
            }
            if !(tr == ScalarType::U8 || tr.is_float()) {
                return Err(ply_err(
                    path,
                    format!("unsupported vertex colour type {tr:?} (uchar, or float in 0..1, expected)"),
                ));
            }
            Some(([r, g, b], tr))
        }
        _ => return Err(ply_err(path, "vertex colour is incomplete: need all of red, green, blue or none")),
    };
    Ok(VertexLayout { xyz, rgb })
}

/// Index of the face's vertex-index list among its properties.
fn face_layout(path: &Path, el: &Element) -> Result<usize, IoError> {
    let i = el
        .props
        .iter()
        .position(|p| p.name == "vertex_indices" || p.name == "vertex_index")
        .ok_or_else(|| ply_err(path, "face element has no `vertex_indices` (or `vertex_index`) property"))?;
    match el.props[i].kind {
        PropKind::List { item, .. } if !item.is_float() => Ok(i),
        PropKind::List { item, .. } => {
            Err(ply_err(path, format!("unsupported face index type {item:?} (integer expected)")))
        }
        PropKind::Scalar(_) => Err(ply_err(path, "face property `vertex_indices` is a scalar; expected a list")),
    }
}

/// Converts a colour channel to 8 bits: uchar as is, floats 0..1 scaled and clamped.
fn colour_channel(v: f64, t: ScalarType) -> Result<u8, String> {
    if t == ScalarType::U8 {
        return Ok(v as u8);
    }
    if !v.is_finite() {
        return Err(format!("non-finite colour value {v}"));
    }
    Ok((v.clamp(0.0, 1.0) * 255.0).round() as u8)
}

/// What an element is to the mesh.
enum Role {
    Vertex(VertexLayout),
    /// The index of the vertex-index list among the face's properties.
    Face(usize),
    Other,
}

/// Reads the body, element by element, into a mesh.
fn read_body(path: &Path, header: &Header, src: &mut dyn ValueSource) -> Result<TriMesh, IoError> {
    let mut mesh = TriMesh::default();
    let mut n_vertex_elements = 0;
    let mut n_face_elements = 0;
    // Vertex count for index checks: faces may come before vertices only in theory; we require order.
    for el in &header.elements {
        let ctx = |rec: usize, msg: String| {
            ply_err(path, format!("element `{}` record {rec} of {}: {msg}", el.name, el.count))
        };
        // A header count is checked against the bytes left before anything is allocated or looped
        // over, so a few-byte file that claims 2^40 vertices fails at once. Records without
        // properties take no bytes and carry nothing: they are not iterated at all.
        // (vertex and face elements without properties fail their layout check below).
        if el.props.is_empty() && !matches!(el.name.as_str(), "vertex" | "face") {
            continue;
        }
        // The layouts are checked first: they say more about a file than a count does.
        let role = match el.name.as_str() {
            "vertex" => Role::Vertex(vertex_layout(path, el)?),
            "face" => Role::Face(face_layout(path, el)?),
            _ => Role::Other,
        };
        let min_bytes = src.min_record_bytes(el);
        let left = src.remaining();
        if el.count.checked_mul(min_bytes).is_none_or(|need| need > left) {
            return Err(ply_err(
                path,
                format!(
                    "header declares {} `{}` records of at least {min_bytes} bytes each, but only {left} bytes \
                     are left in the file (truncated, or a corrupt count)",
                    el.count, el.name
                ),
            ));
        }
        let cap = el.count;
        match role {
            Role::Vertex(layout) => {
                n_vertex_elements += 1;
                mesh.positions.reserve(cap);
                if layout.rgb.is_some() {
                    mesh.colors.reserve(cap);
                }
                let mut values = vec![0.0f64; el.props.len()];
                for rec in 0..el.count {
                    for (k, p) in el.props.iter().enumerate() {
                        match p.kind {
                            PropKind::Scalar(t) => values[k] = src.read(t).map_err(|m| ctx(rec, m))?,
                            PropKind::List { count, item } => {
                                let n = list_len(src.read(count).map_err(|m| ctx(rec, m))?).map_err(|m| ctx(rec, m))?;
                                src.skip(item, n).map_err(|m| ctx(rec, m))?;
                            }
                        }
                    }
                    let p = layout.xyz.map(|i| values[i] as f32);
                    if p.iter().any(|x| !x.is_finite()) {
                        return Err(ctx(rec, format!("non-finite vertex position {p:?}")));
                    }
                    mesh.positions.push(p);
                    if let Some((idx, t)) = layout.rgb {
                        let mut c = [0u8; 3];
                        for (ch, &i) in c.iter_mut().zip(idx.iter()) {
                            *ch = colour_channel(values[i], t).map_err(|m| ctx(rec, m))?;
                        }
                        mesh.colors.push(c);
                    }
                }
            }
            Role::Face(list_idx) => {
                n_face_elements += 1;
                mesh.faces.reserve(cap);
                let mut poly: Vec<u32> = Vec::new();
                for rec in 0..el.count {
                    for (k, p) in el.props.iter().enumerate() {
                        match p.kind {
                            PropKind::Scalar(t) => {
                                src.read(t).map_err(|m| ctx(rec, m))?;
                            }
                            PropKind::List { count, item } => {
                                let n = list_len(src.read(count).map_err(|m| ctx(rec, m))?).map_err(|m| ctx(rec, m))?;
                                if k != list_idx {
                                    src.skip(item, n).map_err(|m| ctx(rec, m))?;
                                    continue;
                                }
                                poly.clear();
                                for _ in 0..n {
                                    let v = src.read(item).map_err(|m| ctx(rec, m))?;
                                    if v < 0.0 || v >= mesh.positions.len() as f64 {
                                        return Err(ctx(
                                            rec,
                                            format!(
                                                "vertex index {v} out of range ({} vertices read)",
                                                mesh.positions.len()
                                            ),
                                        ));
                                    }
                                    poly.push(v as u32);
                                }
                                if n < 3 {
                                    return Err(ctx(rec, format!("face with {n} vertices (at least 3 needed)")));
                                }
                                // Fan triangulation keeps the polygon's winding.
                                for j in 1..n - 1 {
                                    mesh.faces.push([poly[0], poly[j], poly[j + 1]]);
                                }
                            }
                        }
                    }
                }
            }
            Role::Other => {
                for rec in 0..el.count {
                    for p in &el.props {
                        match p.kind {
                            PropKind::Scalar(t) => src.skip(t, 1).map_err(|m| ctx(rec, m))?,
                            PropKind::List { count, item } => {
                                let n = list_len(src.read(count).map_err(|m| ctx(rec, m))?).map_err(|m| ctx(rec, m))?;
                                src.skip(item, n).map_err(|m| ctx(rec, m))?;
                            }
                        }
                    }
                }
            }
        }
    }
    if n_vertex_elements != 1 {
        return Err(ply_err(path, format!("expected exactly one `vertex` element, found {n_vertex_elements}")));
    }
    if n_face_elements > 1 {
        return Err(ply_err(path, format!("expected at most one `face` element, found {n_face_elements}")));
    }
    Ok(mesh)
}

fn list_len(v: f64) -> Result<usize, String> {
    if v < 0.0 {
        return Err(format!("negative list length {v}"));
    }
    Ok(v as usize)
}

/// Reads a PLY triangle mesh (ASCII or binary, either endian).
///
/// Vertices need float or double `x`, `y`, `z`; `red`, `green`, `blue` are read when present (uchar,
/// or float in 0..1; alpha ignored). Faces come from the `vertex_indices` or `vertex_index` list
/// (any integer count and index type); polygons are split into triangle fans. Other properties and
/// elements are skipped. A point cloud (no face element) gives a mesh with no faces.
pub fn read_ply(path: &Path) -> Result<TriMesh, IoError> {
    let bytes = std::fs::read(path).map_err(|e| IoError::os(path, e))?;
    parse_ply(&bytes, path)
}

/// Parses the bytes of a PLY file as [`read_ply`] does; `path` only names the source in errors
/// (see [`memory_path`](crate::trajectory::memory_path) for in-memory data).
pub fn parse_ply(bytes: &[u8], path: &Path) -> Result<TriMesh, IoError> {
    let header = parse_header(path, bytes)?;
    let body = &bytes[header.body_start..];
    let mesh = match header.encoding {
        Encoding::Ascii => {
            let text = std::str::from_utf8(body).map_err(|_| ply_err(path, "ASCII body is not text"))?;
            read_body(path, &header, &mut AsciiSource { text, pos: 0 })?
        }
        Encoding::BinaryLittle | Encoding::BinaryBig => {
            let mut src = BinarySource { bytes: body, pos: 0, big_endian: header.encoding == Encoding::BinaryBig };
            read_body(path, &header, &mut src)?
        }
    };
    mesh.validate().map_err(|d| ply_err(path, d.to_string()))?;
    Ok(mesh)
}

/// Writes a mesh as binary little-endian PLY: float x, y, z, uchar red, green, blue when the mesh has
/// colours, and faces as `list uchar int vertex_indices`.
pub fn write_ply(path: &Path, mesh: &TriMesh) -> Result<(), IoError> {
    let out = encode_ply(mesh, path)?;
    let file = std::fs::File::create(path).map_err(|e| IoError::os(path, e))?;
    let mut w = std::io::BufWriter::new(file);
    w.write_all(&out).map_err(|e| IoError::os(path, e))?;
    w.flush().map_err(|e| IoError::os(path, e))?;
    Ok(())
}

/// The bytes [`write_ply`] writes; `path` only names the destination in errors.
pub fn encode_ply(mesh: &TriMesh, path: &Path) -> Result<Vec<u8>, IoError> {
    mesh.validate().map_err(|d| ply_err(path, format!("refusing to write an invalid mesh: {d}")))?;
    if mesh.positions.len() > i32::MAX as usize {
        return Err(ply_err(path, "too many vertices for int face indices"));
    }
    let has_colour = !mesh.colors.is_empty();
    let mut header = String::from("ply\nformat binary_little_endian 1.0\ncomment written by s3slam\n");
    header.push_str(&format!("element vertex {}\n", mesh.positions.len()));
    header.push_str("property float x\nproperty float y\nproperty float z\n");
    if has_colour {
        header.push_str("property uchar red\nproperty uchar green\nproperty uchar blue\n");
    }
    header.push_str(&format!("element face {}\n", mesh.faces.len()));
    header.push_str("property list uchar int vertex_indices\nend_header\n");

    let vertex_size = 12 + if has_colour { 3 } else { 0 };
    let mut out = Vec::with_capacity(header.len() + mesh.positions.len() * vertex_size + mesh.faces.len() * 13);
    out.extend_from_slice(header.as_bytes());
    for (i, p) in mesh.positions.iter().enumerate() {
        for x in p {
            out.extend_from_slice(&x.to_le_bytes());
        }
        if has_colour {
            out.extend_from_slice(&mesh.colors[i]);
        }
    }
    for f in &mesh.faces {
        out.push(3);
        for &i in f {
            out.extend_from_slice(&(i as i32).to_le_bytes());
        }
    }
    Ok(out)
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::testdata::shared_data_dir;

    /// A file path `name` in a scratch folder of its own, removed when the pair drops.
    fn tmp(name: &str) -> (std::path::PathBuf, crate::testdata::ScratchDir) {
        let dir = crate::testdata::ScratchDir::new(&format!("io-ply-{name}"));
        (dir.join(name), dir)
    }

    fn sample_mesh(colours: bool) -> TriMesh {
        TriMesh {
            positions: vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.5], [0.0, 1.0, -0.25]],
            colors: if colours { vec![[255, 0, 0], [0, 255, 0], [0, 0, 255], [12, 34, 56]] } else { vec![] },
            faces: vec![[0, 1, 2], [0, 2, 3]],
        }
    }

    fn ply_message(e: IoError) -> String {
        match e {
            IoError::Ply { path, msg } => {
                assert!(!path.as_os_str().is_empty());
                msg
            }
            other => panic!("expected a PLY error, got {other:?}"),
        }
    }

    #[test]
    fn reads_replica_office0_mesh() {
        let path = shared_data_dir().unwrap().join("replica-office0/office0_mesh.ply");
        let mesh = read_ply(&path).unwrap();
        assert_eq!(mesh.num_vertices(), 25149);
        assert_eq!(mesh.num_faces(), 50000);
        assert_eq!(mesh.colors.len(), 25149);
        // A room a few metres across, and not a constant colour.
        let (lo, hi) = mesh.positions.iter().fold(([f32::MAX; 3], [f32::MIN; 3]), |(lo, hi), p| {
            (std::array::from_fn(|k| lo[k].min(p[k])), std::array::from_fn(|k| hi[k].max(p[k])))
        });
        let extent: Vec<f32> = (0..3).map(|k| hi[k] - lo[k]).collect();
        assert!(extent.iter().all(|&e| e > 1.0 && e < 20.0), "extent {extent:?}");
        assert!(mesh.colors.iter().any(|c| c != &mesh.colors[0]));
        assert!(mesh.area() > 10.0);
    }

    #[test]
    fn round_trip_binary_with_and_without_colours() {
        for colours in [true, false] {
            let m = sample_mesh(colours);
            let (p, _dir_p) = tmp(&format!("rt-{colours}.ply"));
            write_ply(&p, &m).unwrap();
            assert_eq!(read_ply(&p).unwrap(), m);
        }
    }

    #[test]
    fn round_trip_of_replica_mesh_is_exact() {
        let m = read_ply(&shared_data_dir().unwrap().join("replica-office0/office0_mesh.ply")).unwrap();
        let (p, _dir_p) = tmp("office0-rt.ply");
        write_ply(&p, &m).unwrap();
        assert_eq!(read_ply(&p).unwrap(), m);
    }

    #[test]
    fn ascii_with_quads_extra_properties_and_float_colours() {
        let text = "ply\r\nformat ascii 1.0\r\ncomment hand made\r\nelement vertex 4\r\n\
            property double x\nproperty double y\nproperty double z\nproperty float nx\n\
            property float red\nproperty float green\nproperty float blue\nproperty float alpha\n\
            property list uchar float uv\n\
            element face 1\nproperty uchar flags\nproperty list int uint vertex_index\n\
            element edge 1\nproperty int a\nproperty int b\nend_header\n\
            0 0 0 1  1 0 0 1  2 0.5 0.25\n\
            1 0 0 1  0 1 0 0.5  0\n\
            1 1 0.5 1  0 0 1 1  1 7\n\
            0 1 -0.25 1  0.0470588 0.133333 0.219608 1  0\n\
            9 4 0 1 2 3\n\
            0 1\n";
        let (p, _dir_p) = tmp("ascii.ply");
        std::fs::write(&p, text).unwrap();
        let m = read_ply(&p).unwrap();
        assert_eq!(m, sample_mesh(true));
    }

    /// Writes the sample mesh in big-endian binary with double positions and int counts by hand.
    #[test]
    fn binary_big_endian_double_positions() {
        let m = sample_mesh(true);
        let mut b = b"ply\nformat binary_big_endian 1.0\nelement vertex 4\nproperty double x\nproperty double y\n\
property double z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nproperty uchar alpha\n\
element face 1\nproperty list int int vertex_indices\nend_header\n"
            .to_vec();
        for (p, c) in m.positions.iter().zip(&m.colors) {
            for x in p {
                b.extend_from_slice(&(*x as f64).to_be_bytes());
            }
            b.extend_from_slice(c);
            b.push(255);
        }
        b.extend_from_slice(&4i32.to_be_bytes());
        for i in 0..4i32 {
            b.extend_from_slice(&i.to_be_bytes());
        }
        let (p, _dir_p) = tmp("be.ply");
        std::fs::write(&p, &b).unwrap();
        assert_eq!(read_ply(&p).unwrap(), m);
    }

    #[test]
    fn malformed_inputs_are_errors_naming_the_problem() {
        let good = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n\
            element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n";
        let (p0, _dir_p0) = tmp("good.ply");
        std::fs::write(&p0, good).unwrap();
        assert_eq!(read_ply(&p0).unwrap().num_faces(), 1);

        let cases: &[(&str, String, &str)] = &[
            ("not-ply", "hello\n".into(), "not a PLY"),
            ("no-end", "ply\nformat ascii 1.0\nelement vertex 3\n".into(), "end_header"),
            ("bad-format", good.replace("ascii", "binary_middle_endian"), "unsupported format"),
            ("bad-type", good.replace("float x", "quad x"), "unknown type `quad`"),
            ("int-x", good.replace("float x", "int x"), "unsupported type"),
            ("no-z", good.replace("property float z\n", ""), "no `z`"),
            ("index-range", good.replace("3 0 1 2", "3 0 1 7"), "out of range"),
            ("short-face", good.replace("3 0 1 2", "2 0 1"), "2 vertices"),
            ("truncated", good.replace("3 0 1 2\n", "3 0 1"), "unexpected end of file"),
            ("garbage", good.replace("1 0 0", "1 zero 0"), "cannot parse `zero`"),
            ("nan", good.replace("1 0 0", "1 nan 0"), "non-finite"),
            ("no-faces-list", good.replace("vertex_indices", "corners"), "no `vertex_indices`"),
            (
                "partial-colour",
                good.replace("property float z\n", "property float z\nproperty uchar red\n"),
                "incomplete",
            ),
            (
                "ushort-colour",
                good.replace(
                    "property float z\n",
                    "property float z\nproperty ushort red\nproperty ushort green\nproperty ushort blue\n",
                ),
                "unsupported vertex colour type",
            ),
        ];
        for (name, text, want) in cases {
            let (p, _dir_p) = tmp(&format!("{name}.ply"));
            std::fs::write(&p, text).unwrap();
            let msg = ply_message(read_ply(&p).unwrap_err());
            assert!(msg.contains(want), "{name}: `{msg}` lacks `{want}`");
        }
        // Truncated binary body.
        let m = sample_mesh(true);
        let (p, _dir_p) = tmp("trunc.ply");
        write_ply(&p, &m).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        std::fs::write(&p, &bytes[..bytes.len() - 5]).unwrap();
        assert!(ply_message(read_ply(&p).unwrap_err()).contains("unexpected end of file"));
        // Missing file is an OS error naming the path.
        let (missing, _dir_missing) = tmp("does-not-exist.ply");
        let e = read_ply(&missing).unwrap_err();
        assert!(e.to_string().contains("does-not-exist.ply"), "{e}");
    }

    #[test]
    fn header_counts_beyond_the_body_fail_before_allocating() {
        let name = Path::new("<counts>");
        // A few bytes that claim 2^40 vertices (ASCII and binary), 2^64 - 1 faces, or an overflow of
        // count × record size: each is refused at once, naming the element.
        let huge_vertices = "ply\nformat ascii 1.0\nelement vertex 1099511627776\nproperty float x\n\
            property float y\nproperty float z\nend_header\n0 0 0\n";
        let msg = ply_message(parse_ply(huge_vertices.as_bytes(), name).unwrap_err());
        assert!(msg.contains("1099511627776 `vertex` records of at least 5 bytes"), "{msg}");
        let binary = huge_vertices.replace("ascii", "binary_little_endian");
        let msg = ply_message(parse_ply(binary.as_bytes(), name).unwrap_err());
        assert!(msg.contains("at least 12 bytes each, but only 6 bytes"), "{msg}");
        let huge_faces = "ply\nformat binary_little_endian 1.0\nelement vertex 0\nproperty float x\nproperty float y\n\
            property float z\nelement face 18446744073709551615\nproperty list uchar int vertex_indices\nend_header\n";
        let msg = ply_message(parse_ply(huge_faces.as_bytes(), name).unwrap_err());
        assert!(msg.contains("`face` records"), "{msg}");
        // Exactly enough bytes for the declared records still reads (the bound is not off by one).
        let exact = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n\
            property float z\nend_header\n1 2 3";
        assert_eq!(parse_ply(exact.as_bytes(), name).unwrap().positions, vec![[1.0, 2.0, 3.0]]);
        let exact_bin = b"ply\nformat binary_big_endian 1.0\nelement vertex 1\nproperty float x\nproperty float y\n\
            property float z\nend_header\n\x3f\x80\0\0\0\0\0\0\0\0\0\0";
        assert_eq!(parse_ply(exact_bin, name).unwrap().positions, vec![[1.0, 0.0, 0.0]]);
    }

    #[test]
    fn elements_without_properties_are_not_iterated() {
        // 2^64 - 1 records of nothing: skipped at once (iterating them would never end).
        let text = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\n\
            element nothing 18446744073709551615\nend_header\n1 2 3\n";
        assert_eq!(parse_ply(text.as_bytes(), Path::new("<empty-el>")).unwrap().positions.len(), 1);
        // A vertex or face element without properties is an error, not a skip.
        let no_xyz = "ply\nformat ascii 1.0\nelement vertex 5\nend_header\n";
        assert!(ply_message(parse_ply(no_xyz.as_bytes(), Path::new("<v>")).unwrap_err()).contains("no `x`"));
    }

    #[test]
    fn writer_rejects_invalid_mesh() {
        let mut m = sample_mesh(true);
        m.faces.push([0, 1, 9]);
        assert!(ply_message(write_ply(&tmp("bad-write.ply").0, &m).unwrap_err()).contains("invalid mesh"));
    }
}
