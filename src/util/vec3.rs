//! 3-vectors as plain `[f64; 3]`: the handful of operations the surface,
//! the mesh, the slope parameters, the figures and the simulator all need,
//! written once.
//!
//! Each is the textbook expression in a fixed order (`dot` sums x, y, z from
//! the left; `cross` is `a[1]*b[2] - a[2]*b[1]`, ...): the results are
//! pinned to the digit by the golden files, so a change here is a change of
//! every published number.

/// A point or a direction in mm.
pub(crate) type Vec3 = [f64; 3];

/// `a + b`.
#[inline]
pub fn add(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

/// `a − b`.
#[inline]
pub fn sub(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

/// `s a`.
#[inline]
pub fn scale(a: Vec3, s: f64) -> Vec3 {
    [a[0] * s, a[1] * s, a[2] * s]
}

/// `a · b`.
#[inline]
pub fn dot(a: Vec3, b: Vec3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// `a × b`.
#[inline]
pub fn cross(a: Vec3, b: Vec3) -> Vec3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// The Euclidean length `|a|`.
#[inline]
pub fn norm(a: Vec3) -> f64 {
    dot(a, a).sqrt()
}

/// `a / |a|`, each component divided by the length; `None` when the
/// length is zero or not finite (no direction to speak of).
#[inline]
pub fn normalise(a: Vec3) -> Option<Vec3> {
    let n = norm(a);
    if n > 0.0 && n.is_finite() {
        Some([a[0] / n, a[1] / n, a[2] / n])
    } else {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_right_handed_axes_cross_into_each_other() {
        let (x, y, z) = ([1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]);
        assert_eq!(cross(x, y), z);
        assert_eq!(cross(y, z), x);
        assert_eq!(cross(z, x), y);
        assert_eq!(cross(y, x), [0.0, 0.0, -1.0]);
    }

    #[test]
    fn sums_differences_and_lengths_are_the_componentwise_ones() {
        let (a, b) = ([1.0, -2.0, 3.0], [0.5, 4.0, -1.0]);
        assert_eq!(add(a, b), [1.5, 2.0, 2.0]);
        assert_eq!(sub(a, b), [0.5, -6.0, 4.0]);
        assert_eq!(scale(a, -2.0), [-2.0, 4.0, -6.0]);
        assert_eq!(dot(a, b), 0.5 - 8.0 - 3.0);
        assert_eq!(norm([3.0, 4.0, 12.0]), 13.0);
    }

    #[test]
    fn a_vector_without_a_length_has_no_direction() {
        assert_eq!(normalise([0.0, 3.0, 4.0]), Some([0.0, 0.6, 0.8]));
        assert_eq!(normalise([0.0; 3]), None);
        assert_eq!(normalise([f64::INFINITY, 0.0, 0.0]), None);
        assert_eq!(normalise([f64::NAN, 1.0, 0.0]), None);
    }

    #[test]
    fn the_components_are_summed_from_the_left() {
        // (1 + 1e16) − 1e16 is 0 in f64, 1 + (1e16 − 1e16) is 1: the order
        // is part of the contract (the golden files).
        assert_eq!(dot([1.0, 1e16, -1e16], [1.0; 3]), 0.0);
    }
}
