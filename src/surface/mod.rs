//! Reference surfaces: B-spline evaluation, least-squares fitting with
//! parameter correction, point inversion, the plane and a nominal lattice.
//!
//! By job: `types` what every reference yields (`Fit`, `FootPoint`,
//! `FitError`); `bspline` the spline itself; `parameterisation` where the
//! nodes sit before a fit (chord lengths, knots, basis matrix, arc
//! lengths); `normal_equations` the sparse least squares; `projection` the
//! Newton point inversion and parameter correction; `fit` the spline fit
//! from settings; `plane`, `nominal` the other references; `auto` and
//! `transmission` what a fit takes away from a sinusoid.

pub mod auto;
pub mod bspline;
pub mod fit;
pub mod nominal;
pub mod normal_equations;
pub mod parameterisation;
pub mod plane;
pub mod projection;
pub mod transmission;
pub mod types;

pub use auto::{auto_shape, AutoShape};
pub use bspline::{BSplineSurface, KnotVector};
pub use fit::{fit_scan, ControlPoints, FitSettings};
pub use nominal::{Align, Nominal, NominalError, NominalNode, NormalSource, RigidAlignment};
pub use projection::project_point;
pub use transmission::{removed_fractions, Probe, Removed, SplineProbes};
pub use types::{Fit, FitError, FootPoint, NormalEquations, SurfaceKind};

/// The reference surface `settings` ask for: the least-squares plane for
/// `ControlPoints::Plane`, otherwise the B-spline fit (`Auto` must have
/// been resolved with [`auto_shape`]).
pub(crate) fn fit_reference(
    scan: &crate::scan::Scan,
    settings: &FitSettings,
) -> Result<Fit, FitError> {
    match settings.control_points {
        ControlPoints::Plane => plane::fit_plane(scan),
        _ => fit_scan(scan, settings),
    }
}
