//! Reference surfaces: B-spline evaluation, least-squares fitting with
//! parameter correction, and point inversion.

pub mod auto;
pub mod bspline;
pub mod fit;
pub mod plane;
pub mod transmission;

pub use auto::{auto_shape, AutoShape};
pub use bspline::{BSplineSurface, KnotVector};
pub use fit::{fit_scan, ControlPoints, Fit, FitError, FitSettings, FootPoint, SurfaceKind};
pub use transmission::{removed_fractions, Probe, Removed};
