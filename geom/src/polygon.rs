//! Point-in-polygon for drivable-area checks (lanelet polygons are simple but not convex).

use crate::P2;

/// Even-odd crossing test; `poly` is a closed ring given without repeating the first vertex
/// (a repeated closing vertex is harmless).
pub fn point_in_polygon(p: P2, poly: &[P2]) -> bool {
    let n = poly.len();
    if n < 3 {
        return false;
    }
    let mut inside = false;
    let mut j = n - 1;
    for i in 0..n {
        let (a, b) = (poly[i], poly[j]);
        if (a.y > p.y) != (b.y > p.y) {
            let x_cross = a.x + (p.y - a.y) * (b.x - a.x) / (b.y - a.y);
            if p.x < x_cross {
                inside = !inside;
            }
        }
        j = i;
    }
    inside
}

/// Signed area (positive when counter-clockwise).
pub fn signed_area(poly: &[P2]) -> f64 {
    let n = poly.len();
    (0..n)
        .map(|i| {
            let (a, b) = (poly[i], poly[(i + 1) % n]);
            a.x * b.y - b.x * a.y
        })
        .sum::<f64>()
        * 0.5
}

/// Axis-aligned bounds (min, max) of a point set; `None` when empty.
pub fn bounds(pts: &[P2]) -> Option<(P2, P2)> {
    let first = *pts.first()?;
    Some(pts.iter().fold((first, first), |(lo, hi), p| {
        (
            P2::new(lo.x.min(p.x), lo.y.min(p.y)),
            P2::new(hi.x.max(p.x), hi.y.max(p.y)),
        )
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn concave_polygon() {
        // An L-shape: the notch at (1.5, 1.5) is outside.
        let l = [
            P2::new(0.0, 0.0),
            P2::new(2.0, 0.0),
            P2::new(2.0, 1.0),
            P2::new(1.0, 1.0),
            P2::new(1.0, 2.0),
            P2::new(0.0, 2.0),
        ];
        assert!(point_in_polygon(P2::new(0.5, 0.5), &l));
        assert!(point_in_polygon(P2::new(0.5, 1.5), &l));
        assert!(point_in_polygon(P2::new(1.5, 0.5), &l));
        assert!(!point_in_polygon(P2::new(1.5, 1.5), &l));
        assert!(!point_in_polygon(P2::new(-0.1, 0.5), &l));
        assert!((signed_area(&l) - 3.0).abs() < 1e-12);
        let (lo, hi) = bounds(&l).unwrap_or((P2::origin(), P2::origin()));
        assert_eq!((lo.x, hi.y), (0.0, 2.0));
    }
}
