//! A nominal surface as the reference (the F-operator when the part's
//! geometry is known: the `[ipp] plan`, or a CAD lattice of the scan's
//! nodes). No spline is fitted, so nothing of the texture band is taken
//! away by a fit: the residual of node `(i, j)` is `(p − q)·N`, with `q`
//! the nominal point and `N` the nominal unit normal of that node, and the
//! foot point is `q` (the Laplace–Beltrami mesh is the nominal lattice).
//!
//! Normals come from the file, or are derived from the nominal lattice by
//! central differences (second-order one-sided ones at its edges and
//! holes): `N = unit(∂q/∂i × ∂q/∂j)`, the orientation of the B-spline fit's
//! `S_u × S_v` (u along i, v along j), so residual signs agree with the
//! default pipeline on the same part.
//!
//! "Then fit only what the user asks for": [`Align::Rigid`] is the
//! least-squares rigid motion of the measured points onto the nominal
//! along its normals, Gauss–Newton on `d_k ≈ d_k⁰ + t·N_k + ω·((p_k − c)
//! × N_k)` with the exact rotation applied after each step. A nominal that
//! does not fix every rigid mode (a plane: in-plane translation and the
//! rotation about its normal; a cylinder: the axial translation and
//! rotation) is solved in the well-determined subspace, and the modes held
//! fixed are reported.

use super::parameterisation::arc_lengths;
use super::transmission::{Probe, Removed};
use super::types::FootPoint;
use crate::scan::Scan;
use crate::util::vec3::{cross, dot, norm, normalise, sub};
use nalgebra::{Matrix6, Rotation3, SymmetricEigen, Vector3, Vector6};
use serde::{Deserialize, Serialize};
use std::fmt;

/// A normal from a file may differ from unit length by this much (the
/// plan's rule: six printed digits).
pub(crate) const NORMAL_TOLERANCE: f64 = 1e-6;

/// A rigid mode whose eigenvalue of the (scaled) normal equations is below
/// this fraction of the largest is not determined by the nominal's shape
/// (a lever ratio below 1e-3) and is held fixed.
pub(crate) const MODE_CUTOFF: f64 = 1e-6;

/// The rigid alignment stops when a step moves no point by more than this
/// (mm), or after [`MAX_ALIGN_ITERATIONS`].
pub(crate) const ALIGN_STEP_MM: f64 = 1e-12;
pub(crate) const MAX_ALIGN_ITERATIONS: usize = 30;

/// One node of a nominal file.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NominalNode {
    pub i: usize,
    pub j: usize,
    pub point: [f64; 3],
    /// Outward unit normal, if the file gives one.
    pub normal: Option<[f64; 3]>,
}

/// Where the nominal normals came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NormalSource {
    /// Given per node (`nx,ny,nz`, the plan format).
    File,
    /// Derived from the nominal lattice by differences.
    Lattice,
}

/// The nominal lattice: a point and a unit normal per node it has.
#[derive(Clone, Debug, PartialEq)]
pub struct Nominal {
    pub nu: usize,
    pub nv: usize,
    /// `(point, normal)` per node, `i * nv + j`.
    nodes: Vec<Option<([f64; 3], [f64; 3])>>,
    pub normals: NormalSource,
}

/// Why a nominal cannot serve as the reference of a scan.
#[derive(Clone, Debug, PartialEq)]
pub enum NominalError {
    Empty,
    Duplicate {
        i: usize,
        j: usize,
    },
    NonFinite {
        i: usize,
        j: usize,
    },
    /// Some nodes have a normal and others not.
    MixedNormals {
        i: usize,
        j: usize,
    },
    BadNormal {
        i: usize,
        j: usize,
        length: f64,
    },
    /// No normal can be derived: too few neighbours, or they are collinear.
    NoDerivedNormal {
        i: usize,
        j: usize,
        why: &'static str,
    },
    LatticeSize {
        scan: (usize, usize),
        nominal: (usize, usize),
    },
    MissingNode {
        i: usize,
        j: usize,
    },
}

impl fmt::Display for NominalError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        use NominalError::*;
        match self {
            Empty => write!(f, "the nominal has no node"),
            Duplicate { i, j } => write!(f, "node ({i}, {j}) is in the nominal twice"),
            NonFinite { i, j } => write!(f, "node ({i}, {j}) of the nominal is not finite"),
            MixedNormals { i, j } => write!(
                f,
                "node ({i}, {j}) of the nominal has no normal while others have one; give \
                 nx,ny,nz on every node or on none"
            ),
            BadNormal { i, j, length } if *length == 0.0 => write!(
                f,
                "the nominal normal of node ({i}, {j}) is zero; it must be a unit vector"
            ),
            BadNormal { i, j, length } => write!(
                f,
                "the nominal normal of node ({i}, {j}) has length {length}, not 1"
            ),
            NoDerivedNormal { i, j, why } => write!(
                f,
                "the normal of nominal node ({i}, {j}) cannot be derived from the lattice: \
                 {why}; give nx,ny,nz in the nominal file"
            ),
            LatticeSize { scan, nominal } => write!(
                f,
                "the nominal is a {} x {} lattice but the scan is {} x {}; a nominal reference \
                 needs the scan's own lattice",
                nominal.0, nominal.1, scan.0, scan.1
            ),
            MissingNode { i, j } => write!(
                f,
                "measured node ({i}, {j}) has no nominal point, so it has no reference"
            ),
        }
    }
}

impl std::error::Error for NominalError {}

impl Nominal {
    /// The lattice of `nodes` (its size from the largest indices), with the
    /// file's normals checked or, without any, derived from the lattice.
    pub fn new(nodes: &[NominalNode]) -> Result<Nominal, NominalError> {
        let nu = nodes
            .iter()
            .map(|n| n.i + 1)
            .max()
            .ok_or(NominalError::Empty)?;
        let nv = nodes.iter().map(|n| n.j + 1).max().unwrap_or(0);
        let with_normals = nodes[0].normal.is_some();
        let mut points = vec![None; nu * nv];
        let mut normals = vec![None; nu * nv];
        for n in nodes {
            let (i, j) = (n.i, n.j);
            if points[i * nv + j].is_some() {
                return Err(NominalError::Duplicate { i, j });
            }
            if n.point
                .iter()
                .chain(n.normal.iter().flatten())
                .any(|x| !x.is_finite())
            {
                return Err(NominalError::NonFinite { i, j });
            }
            if n.normal.is_some() != with_normals {
                let (i, j) = if with_normals {
                    (i, j)
                } else {
                    (nodes[0].i, nodes[0].j)
                };
                return Err(NominalError::MixedNormals { i, j });
            }
            if let Some(normal) = n.normal {
                let length = norm(normal);
                if (length - 1.0).abs() > NORMAL_TOLERANCE {
                    return Err(NominalError::BadNormal { i, j, length });
                }
            }
            points[i * nv + j] = Some(n.point);
            normals[i * nv + j] = n.normal;
        }
        let source = match with_normals {
            true => NormalSource::File,
            false => NormalSource::Lattice,
        };
        if source == NormalSource::Lattice {
            normals = derived_normals(nu, nv, &points)?;
        }
        let nodes = points
            .iter()
            .zip(&normals)
            .map(|(p, n)| p.zip(*n))
            .collect();
        Ok(Nominal {
            nu,
            nv,
            nodes,
            normals: source,
        })
    }

    /// The nominal point and unit normal of node `(i, j)`.
    pub fn node(&self, i: usize, j: usize) -> Option<([f64; 3], [f64; 3])> {
        (i < self.nu && j < self.nv)
            .then(|| self.nodes[i * self.nv + j])
            .flatten()
    }

    /// The foot point of every measured node (in `Scan::iter_measured`
    /// order): the nominal point, its normal, and `(p − q)·N`. `u`, `v` are
    /// the node's lattice indices scaled to [0, 1] (there is no spline
    /// parameter).
    pub fn feet(&self, scan: &Scan) -> Result<Vec<FootPoint>, NominalError> {
        if (scan.nu, scan.nv) != (self.nu, self.nv) {
            return Err(NominalError::LatticeSize {
                scan: (scan.nu, scan.nv),
                nominal: (self.nu, self.nv),
            });
        }
        let scale = |k: usize, n: usize| k as f64 / (n.max(2) - 1) as f64;
        scan.iter_measured()
            .map(|(i, j, p)| {
                let (q, n) = self.node(i, j).ok_or(NominalError::MissingNode { i, j })?;
                Ok(FootPoint {
                    u: scale(i, self.nu),
                    v: scale(j, self.nv),
                    point: q,
                    normal: n,
                    residual: dot(sub(p, q), n),
                })
            })
            .collect()
    }
}

/// `unit(∂q/∂i × ∂q/∂j)` at every node that has a point.
fn derived_normals(
    nu: usize,
    nv: usize,
    points: &[Option<[f64; 3]>],
) -> Result<Vec<Option<[f64; 3]>>, NominalError> {
    let at = |i: isize, j: isize| -> Option<[f64; 3]> {
        let inside = i >= 0 && j >= 0 && (i as usize) < nu && (j as usize) < nv;
        inside
            .then(|| points[i as usize * nv + j as usize])
            .flatten()
    };
    let mut normals = vec![None; nu * nv];
    for i in 0..nu {
        for j in 0..nv {
            let (ii, jj) = (i as isize, j as isize);
            let Some(q) = at(ii, jj) else { continue };
            let du = derivative(q, &|k| at(ii + k, jj));
            let dv = derivative(q, &|k| at(ii, jj + k));
            let (Some(du), Some(dv)) = (du, dv) else {
                let why = "it has no nominal neighbour along one lattice direction";
                return Err(NominalError::NoDerivedNormal { i, j, why });
            };
            let why = "its neighbours are collinear";
            let n = normalise(cross(du, dv)).ok_or(NominalError::NoDerivedNormal { i, j, why })?;
            normals[i * nv + j] = Some(n);
        }
    }
    Ok(normals)
}

/// The derivative along one lattice direction at `q` (offset 0) from its
/// neighbours at offsets ±1, ±2: central where both sides exist, else the
/// second-order one-sided difference, else the first-order one (across a
/// one-node hole if need be).
fn derivative(q: [f64; 3], at: &dyn Fn(isize) -> Option<[f64; 3]>) -> Option<[f64; 3]> {
    let combine = |terms: &[(f64, [f64; 3])]| {
        let mut d = [0.0; 3];
        for (w, p) in terms {
            for a in 0..3 {
                d[a] += w * p[a];
            }
        }
        d
    };
    match (at(-2), at(-1), at(1), at(2)) {
        (_, Some(m), Some(p), _) => Some(combine(&[(0.5, p), (-0.5, m)])),
        (_, None, Some(p), Some(pp)) => Some(combine(&[(-1.5, q), (2.0, p), (-0.5, pp)])),
        (Some(mm), Some(m), None, _) => Some(combine(&[(1.5, q), (-2.0, m), (0.5, mm)])),
        (_, None, Some(p), None) => Some(sub(p, q)),
        (None, Some(m), None, _) => Some(sub(q, m)),
        // Across a one-node hole.
        (_, None, None, Some(pp)) => Some(combine(&[(0.5, pp), (-0.5, q)])),
        (Some(mm), None, None, _) => Some(combine(&[(0.5, q), (-0.5, mm)])),
        _ => None,
    }
}

/// What is fitted on top of the nominal (`[reference] align`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Align {
    /// Nothing: the scan is taken in the nominal's coordinates as it is.
    #[default]
    None,
    /// The least-squares rigid motion of the measured points onto the
    /// nominal along its normals.
    Rigid,
}

/// The rigid modes the nominal does not determine, held at zero.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct HeldFixed {
    /// Directions of translations held fixed (an orthonormal basis).
    pub translations: Vec<[f64; 3]>,
    /// Rotations (or screw motions) held fixed, beyond those translations.
    pub rotations: Vec<HeldRotation>,
}

/// An undetermined rotation: its axis, the point of the axis nearest the
/// nominal's centroid, and its pitch (mm of translation along the axis
/// per radian; 0 for a plain rotation, non-zero for a helical nominal's
/// screw motion).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HeldRotation {
    pub axis: [f64; 3],
    pub point_mm: [f64; 3],
    pub pitch_mm: f64,
}

/// The rigid motion that takes the measured points onto the nominal:
/// `p' = R p + t` (part coordinates, mm).
#[derive(Clone, Debug, PartialEq)]
pub struct RigidAlignment {
    pub rotation: [[f64; 3]; 3],
    pub translation_mm: [f64; 3],
    /// The rotation as a rotation vector (axis × angle, rad).
    pub rotation_rad: [f64; 3],
    /// The nominal points' centroid: the centre the modes are solved about.
    pub(crate) centre_mm: [f64; 3],
    pub iterations: usize,
    pub converged: bool,
    /// RMS of the residual before the alignment and after each step (mm).
    pub rms_history: Vec<f64>,
    pub held_fixed: HeldFixed,
    /// The final normal equations, for what the alignment removes.
    modes: Modes,
}

/// The rigid modes' normal equations at a pose: columns `[N, (p − c) × N /
/// L]` per node, `L` the points' RMS distance from `c` (so translation and
/// rotation columns have the same scale), and their pseudo-inverse on the
/// determined subspace.
#[derive(Clone, Debug, PartialEq)]
struct Modes {
    centre: [f64; 3],
    scale: f64,
    pinv: Matrix6<f64>,
    /// Eigenvectors of the undetermined modes.
    null: Vec<Vector6<f64>>,
}

impl Modes {
    fn column(&self, p: [f64; 3], n: [f64; 3]) -> Vector6<f64> {
        let m = cross(sub(p, self.centre), n);
        let s = 1.0 / self.scale;
        Vector6::new(n[0], n[1], n[2], m[0] * s, m[1] * s, m[2] * s)
    }

    /// The modes at the pose `points`, with the modes `fixed` projected
    /// out (they stay undetermined whatever the pose).
    fn at(
        points: &[[f64; 3]],
        feet: &[FootPoint],
        centre: [f64; 3],
        scale: f64,
        fixed: &[Vector6<f64>],
    ) -> Modes {
        let mut modes = Modes {
            centre,
            scale,
            pinv: Matrix6::zeros(),
            null: Vec::new(),
        };
        let mut gram = Matrix6::zeros();
        for (p, f) in points.iter().zip(feet) {
            let a = modes.column(*p, f.normal);
            gram += a * a.transpose();
        }
        let mut keep = Matrix6::identity();
        for v in fixed {
            keep -= v * v.transpose();
        }
        let eigen = SymmetricEigen::new(keep * gram * keep);
        let largest = eigen.eigenvalues.max().max(f64::MIN_POSITIVE);
        for (k, &lambda) in eigen.eigenvalues.iter().enumerate() {
            let v = eigen.eigenvectors.column(k).into_owned();
            match lambda > MODE_CUTOFF * largest {
                true => modes.pinv += v * v.transpose() / lambda,
                false => modes.null.push(v),
            }
        }
        modes
    }
}

/// The measured points moved by the rigid motion that best fits them to
/// the nominal, the feet's residuals recomputed at that pose, and the
/// motion.
pub(crate) fn align_rigid(points: &[[f64; 3]], feet: &mut [FootPoint]) -> RigidAlignment {
    let centre = centroid(feet);
    let scale = (feet
        .iter()
        .map(|f| dot(sub(f.point, centre), sub(f.point, centre)))
        .sum::<f64>()
        / feet.len().max(1) as f64)
        .sqrt()
        .max(f64::MIN_POSITIVE);
    let mut rotation = Rotation3::identity();
    let mut translation = Vector3::zeros();
    let mut moved = points.to_vec();
    let mut rms_history = vec![rms(feet)];
    let (mut iterations, mut converged) = (0, false);
    // The modes the nominal's own shape leaves undetermined are held fixed
    // at every pose (fixed correspondences make them determined to second
    // order once the points have moved, which is no information).
    let nominal: Vec<[f64; 3]> = feet.iter().map(|f| f.point).collect();
    let nominal_modes = Modes::at(&nominal, feet, centre, scale, &[]);
    let mut modes = Modes::at(&moved, feet, centre, scale, &nominal_modes.null);
    while iterations < MAX_ALIGN_ITERATIONS && !converged {
        let mut rhs = Vector6::zeros();
        for (p, f) in moved.iter().zip(feet.iter()) {
            rhs -= modes.column(*p, f.normal) * f.residual;
        }
        let x = modes.pinv * rhs;
        let (t, w) = (x.fixed_rows::<3>(0), x.fixed_rows::<3>(3) / scale);
        let step = Rotation3::new(w.into_owned());
        let c = Vector3::from(centre);
        rotation = step * rotation;
        translation = step * (translation - c) + c + t;
        for (m, p) in moved.iter_mut().zip(points) {
            *m = (rotation * Vector3::from(*p) + translation).into();
        }
        for (m, f) in moved.iter().zip(feet.iter_mut()) {
            f.residual = dot(sub(*m, f.point), f.normal);
        }
        iterations += 1;
        rms_history.push(rms(feet));
        converged = t.norm() + w.norm() * scale <= ALIGN_STEP_MM;
        modes = Modes::at(&moved, feet, centre, scale, &nominal_modes.null);
    }
    RigidAlignment {
        rotation: rotation.matrix().transpose().into(),
        translation_mm: translation.into(),
        rotation_rad: rotation.scaled_axis().into(),
        centre_mm: centre,
        iterations,
        converged,
        rms_history,
        held_fixed: held_fixed(&nominal_modes),
        modes,
    }
}

fn centroid(feet: &[FootPoint]) -> [f64; 3] {
    let mut c = [0.0; 3];
    for f in feet {
        for a in 0..3 {
            c[a] += f.point[a];
        }
    }
    c.map(|x| x / feet.len().max(1) as f64)
}

fn rms(feet: &[FootPoint]) -> f64 {
    (feet.iter().map(|f| f.residual * f.residual).sum::<f64>() / feet.len().max(1) as f64).sqrt()
}

/// The undetermined modes as the translations among them and, what is
/// left once those are taken out, rotations about their axes.
fn held_fixed(modes: &Modes) -> HeldFixed {
    let mut projector = Matrix6::zeros();
    for v in &modes.null {
        projector += v * v.transpose();
    }
    let eigen = SymmetricEigen::new(projector.fixed_view::<3, 3>(0, 0).into_owned());
    let translations: Vec<Vector3<f64>> = (0..3)
        .filter(|&k| eigen.eigenvalues[k] > 1.0 - 1e-6)
        .map(|k| eigen.eigenvectors.column(k).into_owned())
        .collect();
    let mut basis: Vec<Vector6<f64>> = Vec::new();
    for v in &modes.null {
        let mut w = *v;
        for t in &translations {
            let along = t.dot(&w.fixed_rows::<3>(0));
            w.fixed_rows_mut::<3>(0).axpy(-along, t, 1.0);
        }
        for b in &basis {
            w -= b * b.dot(&w);
        }
        if w.norm() > 1e-6 {
            basis.push(w.normalize());
        }
    }
    HeldFixed {
        translations: translations.iter().map(|t| tidy((*t).into())).collect(),
        rotations: basis.iter().map(|v| rotation_of(v, modes)).collect(),
    }
}

/// The motion `t + ω × (x − c)` of a scaled mode `[t, ω L]` as a rotation
/// about an axis (with its pitch).
fn rotation_of(v: &Vector6<f64>, modes: &Modes) -> HeldRotation {
    let t = v.fixed_rows::<3>(0).into_owned();
    let w = v.fixed_rows::<3>(3) / modes.scale;
    let w2 = w.norm_squared();
    let point = Vector3::from(modes.centre) + w.cross(&t) / w2;
    // The pitch ω·t/|ω|² does not change when the mode's sign does.
    HeldRotation {
        axis: tidy(w.normalize().into()),
        point_mm: point.into(),
        pitch_mm: w.dot(&t) / w2,
    }
}

/// A direction with round-off zeros cleared and its first component that
/// is not zero positive, so the same modes read the same every time.
fn tidy(v: [f64; 3]) -> [f64; 3] {
    let v = v.map(|x| if x.abs() < 1e-9 { 0.0 } else { x });
    let first = v.iter().copied().find(|x| *x != 0.0).unwrap_or(1.0);
    v.map(|x| x * first.signum() + 0.0)
}

/// The fraction of a sinusoid of each probe's wavelength (along u = lattice
/// index i and v = j, arc length on the nominal) the rigid alignment takes
/// out of the residual, defined as in [`super::transmission`]: `Σ_φ <P
/// s_φ, s_φ> / Σ_φ <s_φ, s_φ>` over the probe's nodes, `P` the
/// least-squares projection onto the determined rigid modes over all nodes.
pub(crate) fn rigid_removed(
    scan: &Scan,
    points: &[[f64; 3]],
    feet: &[FootPoint],
    alignment: &RigidAlignment,
    probes: &[Probe],
) -> Vec<Removed> {
    let arc = arc_lengths(scan, feet);
    let modes = &alignment.modes;
    let columns: Vec<Vector6<f64>> = points
        .iter()
        .zip(feet)
        .map(|(p, f)| modes.column(rotate(alignment, *p), f.normal))
        .collect();
    let fraction = |probe: &Probe, axis: usize| {
        let omega = 2.0 * std::f64::consts::PI / probe.wavelength_mm;
        let (mut in_phase, mut total) = (0.0, 0.0);
        for phase in [0.0, std::f64::consts::FRAC_PI_2] {
            let s: Vec<f64> = arc
                .iter()
                .map(|a| (omega * a[axis] + phase).sin())
                .collect();
            let rhs: Vector6<f64> = columns.iter().zip(&s).map(|(a, s)| a * *s).sum();
            let x = modes.pinv * rhs;
            for (k, (a, s)) in columns.iter().zip(&s).enumerate() {
                if probe.nodes.get(k).copied().unwrap_or(false) {
                    in_phase += a.dot(&x) * s;
                    total += s * s;
                }
            }
        }
        (total > 0.0).then(|| in_phase / total)
    };
    probes
        .iter()
        .map(|probe| Removed {
            wavelength_mm: probe.wavelength_mm,
            u: fraction(probe, 0),
            v: fraction(probe, 1),
        })
        .collect()
}

/// `R p + t` of the alignment.
fn rotate(alignment: &RigidAlignment, p: [f64; 3]) -> [f64; 3] {
    let (r, t) = (&alignment.rotation, alignment.translation_mm);
    [0, 1, 2].map(|a| r[a][0] * p[0] + r[a][1] * p[1] + r[a][2] * p[2] + t[a])
}

/// Nothing is removed without an alignment: every probe's fraction is 0
/// where it has nodes.
pub(crate) fn none_removed(probes: &[Probe]) -> Vec<Removed> {
    probes
        .iter()
        .map(|probe| {
            let zero = probe.nodes.iter().any(|&b| b).then_some(0.0);
            Removed {
                wavelength_mm: probe.wavelength_mm,
                u: zero,
                v: zero,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn node(i: usize, j: usize, point: [f64; 3], normal: Option<[f64; 3]>) -> NominalNode {
        NominalNode {
            i,
            j,
            point,
            normal,
        }
    }

    #[test]
    fn derived_normals_of_a_tilted_plane_are_exact_and_point_like_i_cross_j() {
        let mut nodes = Vec::new();
        for i in 0..4 {
            for j in 0..3 {
                let (x, y) = (i as f64 * 0.5, j as f64 * 0.5);
                // Node (2, 1) is a hole: one-sided differences around it.
                if (i, j) != (2, 1) {
                    nodes.push(node(i, j, [x, y, 0.1 * x - 0.2 * y], None));
                }
            }
        }
        let n = Nominal::new(&nodes).unwrap();
        assert_eq!((n.nu, n.nv, n.normals), (4, 3, NormalSource::Lattice));
        let want = normalise([-0.1, 0.2, 1.0]).unwrap();
        for p in &nodes {
            let (_, normal) = n.node(p.i, p.j).unwrap();
            let e = (0..3)
                .map(|a| (normal[a] - want[a]).abs())
                .fold(0.0, f64::max);
            assert!(e < 1e-15, "node ({}, {}): {normal:?}", p.i, p.j);
        }
        assert_eq!(n.node(2, 1), None);
    }

    #[test]
    fn mixed_duplicate_and_non_unit_normals_are_refused_naming_the_node() {
        let up = Some([0.0, 0.0, 1.0]);
        let e = Nominal::new(&[node(0, 0, [0.0; 3], up), node(0, 1, [0.0; 3], None)]);
        assert_eq!(e, Err(NominalError::MixedNormals { i: 0, j: 1 }));
        let e = Nominal::new(&[node(1, 0, [0.0; 3], up), node(1, 0, [0.0; 3], up)]);
        assert_eq!(
            e.unwrap_err().to_string(),
            "node (1, 0) is in the nominal twice"
        );
        let e = Nominal::new(&[node(0, 0, [0.0; 3], Some([0.0; 3]))]).unwrap_err();
        assert_eq!(
            e.to_string(),
            "the nominal normal of node (0, 0) is zero; it must be a unit vector"
        );
        assert_eq!(Nominal::new(&[]), Err(NominalError::Empty));
    }
}
