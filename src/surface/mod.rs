//! Reference surfaces: B-spline evaluation, least-squares fitting with
//! parameter correction, and point inversion.

pub mod bspline;
pub mod fit;
pub mod nominal;
pub mod transmission;

pub use bspline::{BSplineSurface, KnotVector};
pub use fit::{
    auto_control_points, fit_scan, ControlPoints, Fit, FitError, FitSettings, FootPoint,
};
pub use nominal::{Align, Nominal, NominalError, NominalNode, NormalSource, RigidAlignment};
pub use transmission::{removed_fractions, Probe, Removed};
