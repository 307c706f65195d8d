//! Reference surfaces: B-spline evaluation, least-squares fitting with
//! parameter correction, and point inversion.

pub mod auto;
pub mod bspline;
pub mod fit;
pub mod nominal;
pub mod plane;
pub mod transmission;

pub use auto::{auto_shape, AutoShape};
pub use bspline::{BSplineSurface, KnotVector};
pub use fit::{
    fit_scan, ControlPoints, Fit, FitError, FitSettings, FootPoint, NormalEquations, SurfaceKind,
};
pub use nominal::{Align, Nominal, NominalError, NominalNode, NormalSource, RigidAlignment};
pub use transmission::{removed_fractions, Probe, Removed};

/// The reference surface `settings` ask for: the least-squares plane for
/// `ControlPoints::Plane`, otherwise the B-spline fit (`Auto` must have
/// been resolved with [`auto_shape`]).
pub fn fit_reference(scan: &crate::scan::Scan, settings: &FitSettings) -> Result<Fit, FitError> {
    match settings.control_points {
        ControlPoints::Plane => plane::fit_plane(scan),
        _ => fit_scan(scan, settings),
    }
}
