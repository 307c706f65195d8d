//! The lattice triangle mesh on the reference surface and its cotangent
//! Laplace–Beltrami operator.
//!
//! Vertices are the foot points of the measured nodes. Lattice quad
//! `(i,j),(i+1,j),(i+1,j+1),(i,j+1)` is split along the diagonal
//! `(i,j)–(i+1,j+1)` into `T1 = [(i,j),(i+1,j),(i+1,j+1)]` and
//! `T2 = [(i,j),(i+1,j+1),(i,j+1)]`; a triangle exists when its three nodes
//! were measured. A vertex is *interior* when all six triangles around it
//! exist (valence 6).
//!
//! Sign convention: the stiffness `K` is positive semidefinite,
//! `(K f)_i = Σ_j w_ij (f_i − f_j)` with `w_ij = (cot α_ij + cot β_ij) / 2`,
//! so `−M⁻¹K` approximates the Laplace–Beltrami operator Δ_M. Boundary rows
//! keep only the triangles that exist, which is the natural (zero-flux)
//! boundary condition.

use crate::linalg::LowerCsc;
use crate::util::vec3::{cross, dot, norm, sub};
use std::cmp::Ordering;
use std::collections::BinaryHeap;

/// No vertex at this lattice node.
pub(crate) const NO_VERTEX: u32 = u32::MAX;

/// The median of `values` (the upper one of an even count), 0 for none.
pub(crate) fn median(mut values: Vec<f64>) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    let mid = values.len() / 2;
    *values.select_nth_unstable_by(mid, f64::total_cmp).1
}

/// Triangulated lattice.
#[derive(Clone, Debug)]
pub struct LatticeMesh {
    pub nu: usize,
    pub nv: usize,
    /// Lattice node `i * nv + j` → vertex index, or `NO_VERTEX`.
    pub vertex_of_node: Vec<u32>,
    /// Vertex → lattice node.
    pub node_of_vertex: Vec<usize>,
    /// Vertex positions (mm).
    pub positions: Vec<[f64; 3]>,
}

/// Lumped mass (vertex area) variant (`laplacian = "meyer" | "desbrun"`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MassKind {
    /// Meyer et al. 2002 mixed Voronoi area (obtuse triangles split by area).
    Meyer,
    /// Desbrun et al. 1999: one third of the one-ring area.
    Desbrun,
}

impl MassKind {
    pub fn name(self) -> &'static str {
        match self {
            MassKind::Meyer => "meyer",
            MassKind::Desbrun => "desbrun",
        }
    }
}

impl LatticeMesh {
    /// Builds the mesh from per-node positions (`None` = not measured).
    pub fn new(nu: usize, nv: usize, node_positions: &[Option<[f64; 3]>]) -> Self {
        assert_eq!(node_positions.len(), nu * nv);
        let mut vertex_of_node = vec![NO_VERTEX; nu * nv];
        let mut node_of_vertex = Vec::new();
        let mut positions = Vec::new();
        for (k, p) in node_positions.iter().enumerate() {
            if let Some(p) = p {
                vertex_of_node[k] = node_of_vertex.len() as u32;
                node_of_vertex.push(k);
                positions.push(*p);
            }
        }
        LatticeMesh {
            nu,
            nv,
            vertex_of_node,
            node_of_vertex,
            positions,
        }
    }

    pub fn n_vertices(&self) -> usize {
        self.positions.len()
    }

    /// The lengths of the lattice-axis edges between measured neighbours:
    /// `[along i, along j]`.
    pub(crate) fn axis_edge_lengths(&self) -> [Vec<f64>; 2] {
        let (nu, nv) = (self.nu, self.nv);
        let at = |i: usize, j: usize| {
            let v = self.v(i, j);
            (v != NO_VERTEX).then(|| self.positions[v as usize])
        };
        let mut along = [
            Vec::with_capacity(self.n_vertices()),
            Vec::with_capacity(self.n_vertices()),
        ];
        for i in 0..nu {
            for j in 0..nv {
                let Some(a) = at(i, j) else { continue };
                let next = [
                    (i + 1 < nu).then(|| at(i + 1, j)),
                    (j + 1 < nv).then(|| at(i, j + 1)),
                ];
                for (lengths, b) in along.iter_mut().zip(next) {
                    if let Some(b) = b.flatten() {
                        lengths.push(norm(sub(b, a)));
                    }
                }
            }
        }
        along
    }

    fn v(&self, i: usize, j: usize) -> u32 {
        self.vertex_of_node[i * self.nv + j]
    }

    /// Calls `f` with the vertex indices of every existing triangle, in a
    /// fixed order (quad by quad, T1 then T2), each counter-clockwise in the
    /// `(i, j)` lattice plane.
    pub fn for_each_triangle(&self, mut f: impl FnMut([usize; 3])) {
        if self.nu < 2 || self.nv < 2 {
            return;
        }
        for i in 0..self.nu - 1 {
            for j in 0..self.nv - 1 {
                let a = self.v(i, j);
                let b = self.v(i + 1, j);
                let c = self.v(i + 1, j + 1);
                let d = self.v(i, j + 1);
                if a != NO_VERTEX && c != NO_VERTEX {
                    if b != NO_VERTEX {
                        f([a as usize, b as usize, c as usize]);
                    }
                    if d != NO_VERTEX {
                        f([a as usize, c as usize, d as usize]);
                    }
                }
            }
        }
    }

    /// Number of triangles incident to each vertex.
    pub(crate) fn triangle_counts(&self) -> Vec<u8> {
        let mut count = vec![0u8; self.n_vertices()];
        self.for_each_triangle(|t| {
            for v in t {
                count[v] += 1;
            }
        });
        count
    }

    /// Interior vertices: all six surrounding triangles exist.
    pub fn interior(&self) -> Vec<bool> {
        self.triangle_counts().into_iter().map(|c| c == 6).collect()
    }

    /// Mesh-edge neighbours of lattice node (i, j): an edge exists when one
    /// of its (up to two) triangles does.
    fn for_each_neighbour(&self, i: usize, j: usize, mut f: impl FnMut(usize)) {
        let (nu, nv) = (self.nu as isize, self.nv as isize);
        let has = |a: isize, b: isize| {
            a >= 0 && b >= 0 && a < nu && b < nv && self.v(a as usize, b as usize) != NO_VERTEX
        };
        let (i, j) = (i as isize, j as isize);
        // (neighbour offset, the third corners of its two triangles)
        type Offset = (isize, isize);
        const EDGES: [(Offset, Offset, Offset); 6] = [
            ((0, 1), (1, 1), (-1, 0)),
            ((0, -1), (-1, -1), (1, 0)),
            ((1, 0), (1, 1), (0, -1)),
            ((-1, 0), (-1, -1), (0, 1)),
            ((1, 1), (1, 0), (0, 1)),
            ((-1, -1), (-1, 0), (0, -1)),
        ];
        for ((di, dj), (ai, aj), (bi, bj)) in EDGES {
            if has(i + di, j + dj) && (has(i + ai, j + aj) || has(i + bi, j + bj)) {
                f(self.v((i + di) as usize, (j + dj) as usize) as usize);
            }
        }
    }

    /// Distance along mesh edges from each vertex to the nearest
    /// non-interior vertex (0 on the boundary and around holes; infinite
    /// when the mesh has no boundary vertex in the vertex's component).
    pub fn boundary_distance(&self) -> Vec<f64> {
        self.boundary_distance_within(f64::INFINITY)
    }

    /// [`boundary_distance`](Self::boundary_distance) where it is below
    /// `limit`, and some value of at least `limit` (possibly infinite)
    /// elsewhere: what a test `distance ≥ margin` needs for every margin up
    /// to `limit`. The search stops at `limit`, so its cost follows the
    /// band along the boundary, not the whole mesh. Exact below `limit`
    /// because every vertex on a shortest path to a vertex nearer than
    /// `limit` is nearer still, so it is reached and settled first.
    pub fn boundary_distance_within(&self, limit: f64) -> Vec<f64> {
        let n = self.n_vertices();
        let interior = self.interior();
        #[derive(PartialEq)]
        struct Item(f64, u32);
        impl Eq for Item {}
        impl Ord for Item {
            fn cmp(&self, o: &Self) -> Ordering {
                o.0.total_cmp(&self.0).then(o.1.cmp(&self.1))
            }
        }
        impl PartialOrd for Item {
            fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
                Some(self.cmp(o))
            }
        }
        let mut dist = vec![f64::INFINITY; n];
        let mut heap = BinaryHeap::new();
        for v in 0..n {
            if !interior[v] {
                dist[v] = 0.0;
                heap.push(Item(0.0, v as u32));
            }
        }
        while let Some(Item(d, v)) = heap.pop() {
            if d >= limit {
                break;
            }
            if d > dist[v as usize] {
                continue;
            }
            let node = self.node_of_vertex[v as usize];
            let pv = self.positions[v as usize];
            self.for_each_neighbour(node / self.nv, node % self.nv, |w| {
                let nd = d + norm(sub(self.positions[w], pv));
                if nd < dist[w] {
                    dist[w] = nd;
                    heap.push(Item(nd, w as u32));
                }
            });
        }
        dist
    }

    /// Cotangent stiffness and lumped mass.
    ///
    /// Kept whole on purpose: it is Meyer et al. 2002's cotangent formula
    /// and mixed Voronoi area rules triangle by triangle, read against the
    /// paper line by line.
    pub fn operators(&self, mass_kind: MassKind) -> Operators {
        let n = self.n_vertices();
        let mut mass = vec![0.0; n];
        let mut diag = vec![0.0; n];
        // Off-diagonal weights per vertex towards its three "forward"
        // lattice neighbours: (i, j+1), (i+1, j), (i+1, j+1).
        let mut forward = vec![[0.0f64; 3]; n];
        let mut degenerate = 0usize;
        let slot = |mesh: &LatticeMesh, a: usize, b: usize| -> (usize, usize) {
            // Returns (lower-index vertex, slot) of edge a–b.
            let (lo, hi) = if a < b { (a, b) } else { (b, a) };
            let (nl, nh) = (mesh.node_of_vertex[lo], mesh.node_of_vertex[hi]);
            let s = if nh == nl + 1 {
                0
            } else if nh == nl + mesh.nv {
                1
            } else {
                debug_assert_eq!(nh, nl + mesh.nv + 1);
                2
            };
            (lo, s)
        };
        self.for_each_triangle(|t| {
            let p = [
                self.positions[t[0]],
                self.positions[t[1]],
                self.positions[t[2]],
            ];
            let area2 = norm(cross(sub(p[1], p[0]), sub(p[2], p[0])));
            let scale =
                dot(sub(p[1], p[0]), sub(p[1], p[0])).max(dot(sub(p[2], p[0]), sub(p[2], p[0])));
            if !(area2 > 1e-12 * scale) {
                degenerate += 1;
                return;
            }
            let area = 0.5 * area2;
            let mut cot = [0.0; 3];
            let mut obtuse = None;
            for k in 0..3 {
                let e1 = sub(p[(k + 1) % 3], p[k]);
                let e2 = sub(p[(k + 2) % 3], p[k]);
                let c = dot(e1, e2);
                cot[k] = c / area2;
                if c < 0.0 {
                    obtuse = Some(k);
                }
            }
            for k in 0..3 {
                // Edge opposite vertex k.
                let (a, b) = (t[(k + 1) % 3], t[(k + 2) % 3]);
                let w = 0.5 * cot[k];
                let (lo, s) = slot(self, a, b);
                forward[lo][s] += w;
                diag[a] += w;
                diag[b] += w;
            }
            match mass_kind {
                MassKind::Desbrun => {
                    for &v in &t {
                        mass[v] += area / 3.0;
                    }
                }
                MassKind::Meyer => match obtuse {
                    None => {
                        for k in 0..3 {
                            let ea = sub(p[(k + 1) % 3], p[k]);
                            let eb = sub(p[(k + 2) % 3], p[k]);
                            // Voronoi area: (|e_b|² cot at k+1 + |e_a|² cot at k+2) / 8.
                            mass[t[k]] += (dot(eb, eb) * cot[(k + 1) % 3]
                                + dot(ea, ea) * cot[(k + 2) % 3])
                                / 8.0;
                        }
                    }
                    Some(o) => {
                        for k in 0..3 {
                            mass[t[k]] += if k == o { area / 2.0 } else { area / 4.0 };
                        }
                    }
                },
            }
        });
        Operators {
            nu: self.nu,
            nv: self.nv,
            vertex_of_node: self.vertex_of_node.clone(),
            node_of_vertex: self.node_of_vertex.clone(),
            mass,
            diag,
            forward,
            degenerate_triangles: degenerate,
        }
    }
}

/// The discrete operators on a lattice mesh: lumped mass `M` (vertex areas,
/// mm²) and cotangent stiffness `K` (dimensionless), in the mesh's vertex
/// numbering.
#[derive(Clone, Debug)]
pub struct Operators {
    nu: usize,
    nv: usize,
    vertex_of_node: Vec<u32>,
    node_of_vertex: Vec<usize>,
    pub mass: Vec<f64>,
    /// `K_ii`.
    pub(crate) diag: Vec<f64>,
    /// `w` of the edges to (i, j+1), (i+1, j), (i+1, j+1); `K_ij = −w`.
    pub forward: Vec<[f64; 3]>,
    /// Triangles skipped because their area vanished (coincident feet).
    pub(crate) degenerate_triangles: usize,
}

impl Operators {
    pub fn n(&self) -> usize {
        self.mass.len()
    }

    /// Lattice size `(nu, nv)` and the node (`i·nv + j`) of each vertex.
    pub fn lattice(&self) -> (usize, usize, &[usize]) {
        (self.nu, self.nv, &self.node_of_vertex)
    }

    /// Forward neighbour vertex of `v` in slot `s`, if it exists.
    fn neighbour(&self, v: usize, s: usize) -> Option<usize> {
        let node = self.node_of_vertex[v];
        let (i, j) = (node / self.nv, node % self.nv);
        let (ni, nj) = match s {
            0 => (i, j + 1),
            1 => (i + 1, j),
            _ => (i + 1, j + 1),
        };
        if ni >= self.nu || nj >= self.nv {
            return None;
        }
        let w = self.vertex_of_node[ni * self.nv + nj];
        (w != NO_VERTEX).then_some(w as usize)
    }

    #[cfg(test)]
    /// `y = K x`.
    pub(crate) fn apply_stiffness(&self, x: &[f64], y: &mut [f64]) {
        for (v, yv) in y.iter_mut().enumerate() {
            *yv = self.diag[v] * x[v];
        }
        for v in 0..self.n() {
            for s in 0..3 {
                let w = self.forward[v][s];
                if w != 0.0 {
                    if let Some(u) = self.neighbour(v, s) {
                        y[v] -= w * x[u];
                        y[u] -= w * x[v];
                    }
                }
            }
        }
    }

    /// Lower triangle of `M + τ K` restricted to the vertices `active`
    /// (those with positive mass), renumbered `0..active.len()` in order.
    pub(crate) fn shifted_matrix(&self, tau: f64, active: &[usize], index: &[u32]) -> LowerCsc {
        let n = active.len();
        let mut col_ptr = Vec::with_capacity(n + 1);
        let mut row_idx = Vec::with_capacity(4 * n);
        let mut values = Vec::with_capacity(4 * n);
        col_ptr.push(0);
        for (c, &v) in active.iter().enumerate() {
            row_idx.push(c);
            values.push(self.mass[v] + tau * self.diag[v]);
            for s in 0..3 {
                if let Some(u) = self.neighbour(v, s) {
                    let r = index[u];
                    if r != NO_VERTEX && self.forward[v][s] != 0.0 {
                        row_idx.push(r as usize);
                        values.push(-tau * self.forward[v][s]);
                    }
                }
            }
            col_ptr.push(row_idx.len());
        }
        LowerCsc {
            n,
            col_ptr,
            row_idx,
            values,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plane(nu: usize, nv: usize, h: f64) -> LatticeMesh {
        let pos: Vec<_> = (0..nu * nv)
            .map(|k| Some([(k / nv) as f64 * h, (k % nv) as f64 * h, 0.0]))
            .collect();
        LatticeMesh::new(nu, nv, &pos)
    }

    #[test]
    fn regular_split_gives_the_five_point_stencil_and_exact_areas() {
        let h = 0.1;
        let m = plane(6, 7, h);
        let ops = m.operators(MassKind::Meyer);
        let interior = m.interior();
        for v in 0..m.n_vertices() {
            let (i, j) = (m.node_of_vertex[v] / 7, m.node_of_vertex[v] % 7);
            let edge_i = i == 0 || i == 5;
            let edge_j = j == 0 || j == 6;
            let expect = match (edge_i, edge_j) {
                (false, false) => h * h,
                (true, true) => h * h / 4.0,
                _ => h * h / 2.0,
            };
            assert!((ops.mass[v] - expect).abs() < 1e-15, "mass at ({i},{j})");
            assert_eq!(interior[v], !edge_i && !edge_j);
            if !edge_i && !edge_j {
                assert!((ops.diag[v] - 4.0).abs() < 1e-12);
            }
            // Right and down edges weigh 1 (interior) or 1/2 (boundary); the
            // diagonal weighs 0 (both opposite angles are right angles).
            assert!(ops.forward[v][2].abs() < 1e-12);
        }
        // K is symmetric, PSD, annihilates constants.
        let ones = vec![1.0; m.n_vertices()];
        let mut y = vec![0.0; m.n_vertices()];
        ops.apply_stiffness(&ones, &mut y);
        assert!(y.iter().all(|x| x.abs() < 1e-12));
    }

    #[test]
    fn areas_sum_to_the_mesh_area_for_both_mass_kinds() {
        // A curved, irregular mesh with a hole: mass must partition area.
        let (nu, nv) = (9, 8);
        let mut pos: Vec<Option<[f64; 3]>> = (0..nu * nv)
            .map(|k| {
                let (i, j) = ((k / nv) as f64, (k % nv) as f64);
                Some([i * 0.3 + 0.05 * j * j, j * 0.25, (i * 0.4).sin() + 0.1 * j])
            })
            .collect();
        pos[3 * nv + 4] = None;
        let m = LatticeMesh::new(nu, nv, &pos);
        let mut total = 0.0;
        m.for_each_triangle(|t| {
            let p: Vec<_> = t.iter().map(|&v| m.positions[v]).collect();
            total += 0.5 * norm(cross(sub(p[1], p[0]), sub(p[2], p[0])));
        });
        for kind in [MassKind::Meyer, MassKind::Desbrun] {
            let ops = m.operators(kind);
            let s: f64 = ops.mass.iter().sum();
            assert!((s - total).abs() < 1e-12 * total, "{kind:?}");
        }
        // Around the hole no vertex is interior.
        let interior = m.interior();
        let v = |i: usize, j: usize| m.vertex_of_node[i * nv + j] as usize;
        assert!(!interior[v(3, 3)] && !interior[v(2, 4)] && !interior[v(4, 5)]);
        assert!(interior[v(6, 2)]);
    }

    /// The search cut at a limit gives the whole search's distances below
    /// it and at least the limit elsewhere, holes and a jittered lattice
    /// included.
    #[test]
    fn the_boundary_distance_within_a_limit_is_exact_below_it() {
        let (nu, nv) = (23, 31);
        let mut nodes = vec![None; nu * nv];
        for i in 0..nu {
            for j in 0..nv {
                let hole =
                    (7..10).contains(&i) && (12..16).contains(&j) || (i * 7 + j * 3) % 41 == 0;
                let jitter = ((i * 31 + j * 17) % 13) as f64 * 0.01;
                nodes[i * nv + j] =
                    (!hole).then_some([i as f64 * 0.5 + jitter, j as f64 * 0.4 - jitter, jitter]);
            }
        }
        let m = LatticeMesh::new(nu, nv, &nodes);
        let whole = m.boundary_distance();
        for limit in [0.0, 0.3, 1.0, 1.7, 2.5, 100.0] {
            let within = m.boundary_distance_within(limit);
            for (w, c) in whole.iter().zip(&within) {
                match *w < limit {
                    true => assert_eq!(w.to_bits(), c.to_bits(), "limit {limit}"),
                    false => assert!(*c >= limit, "limit {limit}: {c} for {w}"),
                }
            }
        }
    }

    #[test]
    fn boundary_distance_is_edge_path_length() {
        let m = plane(11, 11, 0.5);
        let d = m.boundary_distance();
        let v = |i: usize, j: usize| m.vertex_of_node[i * 11 + j] as usize;
        assert_eq!(d[v(0, 3)], 0.0);
        assert!((d[v(1, 5)] - 0.5).abs() < 1e-12);
        assert!((d[v(2, 5)] - 1.0).abs() < 1e-12);
        assert!((d[v(5, 5)] - 2.5).abs() < 1e-12);
    }
}
