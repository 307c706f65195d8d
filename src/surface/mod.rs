//! Reference surfaces: B-spline evaluation, least-squares fitting with
//! parameter correction, and point inversion.

pub mod bspline;
pub mod fit;

pub use bspline::{BSplineSurface, KnotVector};
pub use fit::{fit_scan, Fit, FitError, FitSettings, FootPoint};
