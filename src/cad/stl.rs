//! STL files (binary and ASCII) as a triangulated nominal, in mm, and the
//! closest point of a measured point on the triangles.
//!
//! A facet's normal is that of its vertex winding, `(b − a) × (c − a)`
//! (right hand); the normal a file writes beside it is not read (many
//! writers leave it zero). Vertices with the same coordinates are one
//! vertex, so an edge of one facet only is the mesh's boundary: a foot on
//! it lies outside the nominal by its distance in the facet's plane.
//!
//! The closest point is found through a bounding-volume hierarchy (median
//! splits, built and searched with explicit stacks): a foot inside a facet
//! has that facet's normal; a foot on an edge or vertex has the direction
//! from it to the point, signed by the facet's side, so the residual is the
//! signed distance either way.

use super::{CadError, CadFormat, CadModel, Face, FaceEntry, Foot, Geometry};
use crate::util::vec3::{cross, dot, norm, normalise as unit, sub};
use std::collections::HashMap;
use std::sync::Arc;

/// A triangle mesh with its search tree.
#[derive(Debug)]
pub struct Mesh {
    vertices: Vec<[f64; 3]>,
    triangles: Vec<[u32; 3]>,
    normals: Vec<[f64; 3]>,
    /// Per triangle, whether its edge k (vertex k to k + 1) is a boundary.
    boundary_edge: Vec<[bool; 3]>,
    boundary_vertex: Vec<bool>,
    nodes: Vec<Node>,
    /// Triangle indices in leaf order.
    order: Vec<u32>,
    /// Facets left out: zero area.
    pub degenerate: usize,
}

#[derive(Clone, Copy, Debug)]
struct Node {
    min: [f64; 3],
    max: [f64; 3],
    /// Leaf: `order[start..start + count]`; inner: children at `start`,
    /// `start + 1` (count 0).
    start: u32,
    count: u32,
}

/// Triangles per leaf of the tree.
const LEAF: usize = 8;

/// An STL file's model: one face of triangles.
pub(crate) fn parse_stl(bytes: &[u8]) -> Result<CadModel, CadError> {
    let (binary, triangles) = match binary_count(bytes) {
        Some(n) => (true, binary_triangles(bytes, n)?),
        None => (false, ascii_triangles(bytes)?),
    };
    let mesh = Mesh::new(&triangles)?;
    Ok(CadModel {
        format: CadFormat::Stl { binary },
        faces: vec![FaceEntry::Usable(Face {
            number: 1,
            id: 0,
            line: 0,
            geometry: Geometry::Mesh(Arc::new(mesh)),
            same_sense: true,
            trim: None,
        })],
    })
}

/// The triangle count of a binary STL, if the bytes are one: 84 + 50 n
/// bytes (an ASCII file may start with "solid" too, a binary header also).
fn binary_count(bytes: &[u8]) -> Option<usize> {
    let n = u32::from_le_bytes(bytes.get(80..84)?.try_into().ok()?) as usize;
    let ascii = bytes.trim_ascii_start().starts_with(b"solid");
    let fits = bytes.len() as u64 == 84 + 50 * n as u64;
    (fits || !ascii).then_some(n)
}

fn binary_triangles(bytes: &[u8], n: usize) -> Result<Vec<[[f64; 3]; 3]>, CadError> {
    let room = bytes.len().saturating_sub(84) / 50;
    if room < n {
        return Err(CadError::new(format!(
            "the binary STL says it has {n} triangles but its {} bytes hold {room}: the file is \
             truncated",
            bytes.len()
        )));
    }
    let f = |at: usize| {
        f32::from_le_bytes([bytes[at], bytes[at + 1], bytes[at + 2], bytes[at + 3]]) as f64
    };
    let mut out = Vec::with_capacity(n);
    for t in 0..n {
        let base = 84 + 50 * t + 12;
        let v = |k: usize| [f(base + 12 * k), f(base + 12 * k + 4), f(base + 12 * k + 8)];
        let tri = [v(0), v(1), v(2)];
        if tri.iter().flatten().any(|x| !x.is_finite()) {
            return Err(CadError::new(format!(
                "triangle {} of the STL is not finite",
                t + 1
            )));
        }
        out.push(tri);
    }
    Ok(out)
}

/// `solid … facet normal … outer loop vertex x y z ×3 endloop endfacet …
/// endsolid`, by words; errors name the line.
fn ascii_triangles(bytes: &[u8]) -> Result<Vec<[[f64; 3]; 3]>, CadError> {
    let text = std::str::from_utf8(bytes).map_err(|e| {
        CadError::new(format!(
            "this is neither a STEP file nor an STL file (not UTF-8 text at byte {}, and not a \
             binary STL's 84 + 50 n bytes)",
            e.valid_up_to()
        ))
    })?;
    let mut words = text
        .lines()
        .enumerate()
        .flat_map(|(k, l)| l.split_whitespace().map(move |w| (k + 1, w)));
    match words.next() {
        Some((_, w)) if w.eq_ignore_ascii_case("solid") => {}
        _ => {
            return Err(CadError::new(
                "this is neither a STEP file (ISO-10303-21) nor an STL file (\"solid\" or a \
                 binary STL)",
            ))
        }
    }
    let mut out = Vec::new();
    let mut vertex: Vec<[f64; 3]> = Vec::with_capacity(3);
    let mut last = 1;
    let mut ended = false;
    while let Some((line, w)) = words.next() {
        last = line;
        match w.to_ascii_lowercase().as_str() {
            "vertex" => {
                let mut p = [0.0; 3];
                for c in &mut p {
                    let (l, x) = words.next().ok_or_else(|| {
                        CadError::at(line, "the file ends inside a vertex (truncated?)")
                    })?;
                    *c = x
                        .parse::<f64>()
                        .ok()
                        .filter(|x| x.is_finite())
                        .ok_or_else(|| CadError::at(l, format!("{x:?} is not a coordinate")))?;
                }
                vertex.push(p);
            }
            "endloop" => {
                let [a, b, c] = vertex[..] else {
                    return Err(CadError::at(
                        line,
                        format!("a facet has {} vertices, not 3", vertex.len()),
                    ));
                };
                out.push([a, b, c]);
                vertex.clear();
            }
            "endsolid" => {
                ended = true;
                break;
            }
            _ => {}
        }
    }
    if !ended {
        return Err(CadError::at(
            last,
            "the STL ends before endsolid (truncated?)",
        ));
    }
    Ok(out)
}

impl Mesh {
    /// The mesh of `triangles`, vertices welded, degenerate ones left out.
    pub fn new(triangles: &[[[f64; 3]; 3]]) -> Result<Mesh, CadError> {
        let mut index: HashMap<[u64; 3], u32> = HashMap::new();
        let mut vertices = Vec::new();
        let mut tris = Vec::with_capacity(triangles.len());
        let mut normals = Vec::with_capacity(triangles.len());
        let mut degenerate = 0;
        for t in triangles {
            let Some(n) = unit(cross(sub(t[1], t[0]), sub(t[2], t[0]))) else {
                degenerate += 1;
                continue;
            };
            let mut ids = [0u32; 3];
            for (k, p) in t.iter().enumerate() {
                let key = p.map(|x| (x + 0.0).to_bits());
                let next = vertices.len() as u32;
                ids[k] = *index.entry(key).or_insert(next);
                if ids[k] == next {
                    vertices.push(*p);
                }
            }
            tris.push(ids);
            normals.push(n);
        }
        if tris.is_empty() {
            return Err(CadError::new(
                "the STL has no triangle with an area: no face",
            ));
        }
        let mut edges: HashMap<(u32, u32), u32> = HashMap::new();
        for t in &tris {
            for k in 0..3 {
                let (a, b) = (t[k], t[(k + 1) % 3]);
                *edges.entry((a.min(b), a.max(b))).or_default() += 1;
            }
        }
        let mut boundary_vertex = vec![false; vertices.len()];
        let boundary_edge: Vec<[bool; 3]> = tris
            .iter()
            .map(|t| {
                [0, 1, 2].map(|k| {
                    let (a, b) = (t[k], t[(k + 1) % 3]);
                    let open = edges.get(&(a.min(b), a.max(b))) == Some(&1);
                    if open {
                        boundary_vertex[a as usize] = true;
                        boundary_vertex[b as usize] = true;
                    }
                    open
                })
            })
            .collect();
        let mut mesh = Mesh {
            vertices,
            triangles: tris,
            normals,
            boundary_edge,
            boundary_vertex,
            nodes: Vec::new(),
            order: Vec::new(),
            degenerate,
        };
        mesh.build();
        Ok(mesh)
    }

    /// The mean of the vertices.
    pub fn centroid(&self) -> [f64; 3] {
        let n = self.vertices.len().max(1) as f64;
        let mut c = [0.0; 3];
        for v in &self.vertices {
            for k in 0..3 {
                c[k] += v[k] / n;
            }
        }
        c
    }

    fn corners(&self, t: usize) -> [[f64; 3]; 3] {
        self.triangles[t].map(|v| self.vertices[v as usize])
    }

    /// The tree by median splits along the longest axis of the centroids.
    fn build(&mut self) {
        let centroid = |t: usize| {
            let c = self.corners(t);
            [0, 1, 2].map(|a| (c[0][a] + c[1][a] + c[2][a]) / 3.0)
        };
        let centroids: Vec<[f64; 3]> = (0..self.triangles.len()).map(centroid).collect();
        let mut order: Vec<u32> = (0..self.triangles.len() as u32).collect();
        let mut nodes = vec![Node {
            min: [0.0; 3],
            max: [0.0; 3],
            start: 0,
            count: order.len() as u32,
        }];
        // (node, first, last) still to split.
        let mut stack = vec![(0usize, 0usize, order.len())];
        while let Some((node, lo, hi)) = stack.pop() {
            let (min, max) = self.bounds(&order[lo..hi]);
            nodes[node].min = min;
            nodes[node].max = max;
            if hi - lo <= LEAF {
                nodes[node].start = lo as u32;
                nodes[node].count = (hi - lo) as u32;
                continue;
            }
            let (mut cmin, mut cmax) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
            for &t in &order[lo..hi] {
                for a in 0..3 {
                    cmin[a] = cmin[a].min(centroids[t as usize][a]);
                    cmax[a] = cmax[a].max(centroids[t as usize][a]);
                }
            }
            let axis = (0..3)
                .max_by(|&a, &b| (cmax[a] - cmin[a]).total_cmp(&(cmax[b] - cmin[b])))
                .unwrap_or(0);
            let mid = (lo + hi) / 2;
            order[lo..hi].select_nth_unstable_by(mid - lo, |&a, &b| {
                centroids[a as usize][axis].total_cmp(&centroids[b as usize][axis])
            });
            let left = nodes.len();
            nodes[node].start = left as u32;
            nodes[node].count = 0;
            let blank = nodes[node];
            nodes.push(blank);
            nodes.push(blank);
            stack.push((left, lo, mid));
            stack.push((left + 1, mid, hi));
        }
        self.nodes = nodes;
        self.order = order;
    }

    fn bounds(&self, ts: &[u32]) -> ([f64; 3], [f64; 3]) {
        let (mut min, mut max) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
        for &t in ts {
            for c in self.corners(t as usize) {
                for a in 0..3 {
                    min[a] = min[a].min(c[a]);
                    max[a] = max[a].max(c[a]);
                }
            }
        }
        (min, max)
    }

    /// The nearest point of the mesh to `p`: triangle, point, region.
    fn nearest(&self, p: [f64; 3]) -> (usize, [f64; 3], Region) {
        let mut best = (f64::INFINITY, 0usize, p, Region::Inside);
        let mut stack = vec![0usize];
        while let Some(n) = stack.pop() {
            let node = self.nodes[n];
            if box_distance2(p, node.min, node.max) >= best.0 {
                continue;
            }
            if node.count > 0 {
                let range = node.start as usize..(node.start + node.count) as usize;
                for &t in &self.order[range] {
                    let (q, region) = closest_on_triangle(p, self.corners(t as usize));
                    let d = sub(p, q);
                    let d2 = dot(d, d);
                    if d2 < best.0 {
                        best = (d2, t as usize, q, region);
                    }
                }
            } else {
                let (a, b) = (node.start as usize, node.start as usize + 1);
                let (da, db) = (
                    box_distance2(p, self.nodes[a].min, self.nodes[a].max),
                    box_distance2(p, self.nodes[b].min, self.nodes[b].max),
                );
                // The nearer child last, so it is searched first.
                match da < db {
                    true => stack.extend([b, a]),
                    false => stack.extend([a, b]),
                }
            }
        }
        (best.1, best.2, best.3)
    }

    /// The foot of `p` (u, v: 0; the mesh has no parameters).
    pub fn foot(&self, p: [f64; 3]) -> Option<Foot> {
        let (t, q, region) = self.nearest(p);
        let facet = self.normals[t];
        let d = sub(p, q);
        let side = if dot(d, facet) < 0.0 { -1.0 } else { 1.0 };
        let (normal, on_boundary) = match region {
            Region::Inside => (facet, false),
            Region::Edge(k) => (self.toward(d, side, facet), self.boundary_edge[t][k]),
            Region::Vertex(k) => {
                let v = self.triangles[t][k] as usize;
                (self.toward(d, side, facet), self.boundary_vertex[v])
            }
        };
        let outside_mm = match on_boundary {
            true => {
                let along = dot(d, facet);
                norm([0, 1, 2].map(|a| d[a] - along * facet[a]))
            }
            false => 0.0,
        };
        Some(Foot {
            u: 0.0,
            v: 0.0,
            point: q,
            normal,
            residual: dot(d, normal),
            outside_mm,
        })
    }

    /// The unit direction of `d` signed to the facet's side (the facet's
    /// normal for a point on the mesh).
    fn toward(&self, d: [f64; 3], side: f64, facet: [f64; 3]) -> [f64; 3] {
        match unit(d) {
            Some(u) if norm(d) > 1e-12 => u.map(|x| x * side),
            _ => facet,
        }
    }
}

/// Where on a triangle its closest point lies.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Region {
    Inside,
    /// On edge k (corner k to corner k + 1).
    Edge(usize),
    Vertex(usize),
}

fn box_distance2(p: [f64; 3], min: [f64; 3], max: [f64; 3]) -> f64 {
    (0..3)
        .map(|a| {
            let d = (min[a] - p[a]).max(p[a] - max[a]).max(0.0);
            d * d
        })
        .sum()
}

/// The closest point of triangle `abc` to `p` and its region (Ericson,
/// *Real-Time Collision Detection*, 5.1.5).
fn closest_on_triangle(p: [f64; 3], [a, b, c]: [[f64; 3]; 3]) -> ([f64; 3], Region) {
    let (ab, ac, ap) = (sub(b, a), sub(c, a), sub(p, a));
    let (d1, d2) = (dot(ab, ap), dot(ac, ap));
    if d1 <= 0.0 && d2 <= 0.0 {
        return (a, Region::Vertex(0));
    }
    let bp = sub(p, b);
    let (d3, d4) = (dot(ab, bp), dot(ac, bp));
    if d3 >= 0.0 && d4 <= d3 {
        return (b, Region::Vertex(1));
    }
    let at = |o: [f64; 3], e: [f64; 3], t: f64| [0, 1, 2].map(|k| o[k] + t * e[k]);
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        return (at(a, ab, d1 / (d1 - d3)), Region::Edge(0));
    }
    let cp = sub(p, c);
    let (d5, d6) = (dot(ab, cp), dot(ac, cp));
    if d6 >= 0.0 && d5 <= d6 {
        return (c, Region::Vertex(2));
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        return (at(a, ac, d2 / (d2 - d6)), Region::Edge(2));
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        let w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
        return (at(b, sub(c, b), w), Region::Edge(1));
    }
    let denom = 1.0 / (va + vb + vc);
    let (v, w) = (vb * denom, vc * denom);
    let q = [0, 1, 2].map(|k| a[k] + ab[k] * v + ac[k] * w);
    (q, Region::Inside)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ascii(tris: &[[[f64; 3]; 3]]) -> String {
        let mut s = String::from("solid t\n");
        for t in tris {
            s += "facet normal 0 0 0\nouter loop\n";
            for v in t {
                s += &format!("vertex {} {} {}\n", v[0], v[1], v[2]);
            }
            s += "endloop\nendfacet\n";
        }
        s + "endsolid t\n"
    }

    fn binary(tris: &[[[f64; 3]; 3]]) -> Vec<u8> {
        let mut b = vec![b' '; 80];
        b.extend((tris.len() as u32).to_le_bytes());
        for t in tris {
            b.extend([0u8; 12]);
            for v in t {
                for x in v {
                    b.extend((*x as f32).to_le_bytes());
                }
            }
            b.extend([0u8; 2]);
        }
        b
    }

    /// A 4 × 4 grid of unit squares at z = 0, each split in two.
    fn grid() -> Vec<[[f64; 3]; 3]> {
        let mut t = Vec::new();
        for i in 0..4 {
            for j in 0..4 {
                let (x, y) = (i as f64, j as f64);
                t.push([[x, y, 0.0], [x + 1.0, y, 0.0], [x + 1.0, y + 1.0, 0.0]]);
                t.push([[x, y, 0.0], [x + 1.0, y + 1.0, 0.0], [x, y + 1.0, 0.0]]);
            }
        }
        t
    }

    #[test]
    fn ascii_and_binary_stl_give_the_same_signed_feet_and_the_boundary_distance() {
        for model in [
            parse_stl(ascii(&grid()).as_bytes()),
            parse_stl(&binary(&grid())),
        ] {
            let m = model.unwrap();
            let f = m.face(1).unwrap();
            let foot = f.foot([1.3, 2.7, 0.25], None).unwrap();
            assert_eq!(
                (foot.point, foot.normal, foot.residual),
                ([1.3, 2.7, 0.0], [0.0, 0.0, 1.0], 0.25)
            );
            assert_eq!(foot.outside_mm, 0.0);
            let below = f.foot([2.0, 2.0, -0.5], None).unwrap();
            assert_eq!(below.residual, -0.5);
            // Beyond the edge x = 4 by 0.5 mm, 0.5 mm above.
            let out = f.foot([4.5, 1.5, 0.5], None).unwrap();
            assert!((out.outside_mm - 0.5).abs() < 1e-12, "{out:?}");
            assert!((out.residual - 0.5f64.hypot(0.5)).abs() < 1e-12);
        }
    }

    #[test]
    fn a_truncated_or_foreign_stl_is_refused_with_a_sentence() {
        let mut b = binary(&grid());
        b.truncate(b.len() - 10);
        let e = parse_stl(&b).unwrap_err().to_string();
        assert!(e.contains("truncated"), "{e}");
        let text = ascii(&grid());
        let e = parse_stl(&text.as_bytes()[..text.len() - 30]).unwrap_err();
        assert!(e.to_string().contains("truncated"), "{e}");
        let e = parse_stl(
            b"hello world, this is long enough to have a count somewhere in it........ 1234",
        )
        .unwrap_err();
        assert!(e.to_string().contains("STL"), "{e}");
    }
}
