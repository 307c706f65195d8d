//! The faces of a STEP entity table: every `ADVANCED_FACE` in file order,
//! its surface (PLANE, CYLINDRICAL_SURFACE, CONICAL_SURFACE,
//! SPHERICAL_SURFACE, B_SPLINE_SURFACE_WITH_KNOTS alone or in the rational
//! complex entity), its `same_sense`, and its FACE_BOUNDs' EDGE_LOOPs as
//! polylines along their edges (LINE, CIRCLE, ELLIPSE, POLYLINE,
//! B_SPLINE_CURVE_WITH_KNOTS and its rational complex entity, through
//! SURFACE_CURVE / SEAM_CURVE / INTERSECTION_CURVE), all in mm from the
//! file's length unit (`SI_UNIT` with its prefix, or a
//! `CONVERSION_BASED_UNIT` such as the inch) and angles in radians.
//!
//! A face whose surface or edges are of another entity is kept as
//! unusable, with that entity and its line: choosing it is the error,
//! and the nearest-face search passes it by.

use super::records::{Instance, Record, Table, Value};
use crate::cad::surfaces::{knot_domain, Frame, Nurbs, Surface};
use crate::cad::trim::{Loop, Trim};
use crate::cad::{CadError, CadFormat, CadModel, Face, FaceEntry, Geometry, Unusable};
use crate::surface::bspline::MAX_DEGREE;
use crate::surface::KnotVector;
use crate::util::vec3::{dot, normalise as unit, sub};

mod attributes;
mod curves;

use attributes::{integer, list, logical, real, reals, si_prefix, unsupported};
use curves::{conic, knot_vector, SplineCurve};

/// Entity references are followed at most this deep from a face (face,
/// bound, loop, oriented edge, edge, curve, surface curve, point: 8).
const MAX_REFERENCE_DEPTH: usize = 16;

/// The faces of `table`.
pub fn model(table: &Table) -> Result<CadModel, CadError> {
    let g = Graph {
        table,
        mm: 1.0,
        rad: 1.0,
    };
    let (mm, unit_name) = g.length_unit()?;
    let rad = g.angle_unit()?;
    let g = Graph { table, mm, rad };
    let mut faces = Vec::new();
    for id in &table.order {
        let Some(inst) = table.instances.get(id) else {
            continue;
        };
        if inst.record("ADVANCED_FACE").is_none() {
            continue;
        }
        let number = faces.len() + 1;
        faces.push(match g.face(inst, number) {
            Ok(f) => FaceEntry::Usable(f),
            Err(why) => FaceEntry::Unusable(Unusable {
                number,
                id: inst.id,
                line: inst.line,
                why,
            }),
        });
    }
    if faces.is_empty() {
        return Err(CadError::new(
            "the STEP file has no ADVANCED_FACE, so no face to take as the reference (a \
             wireframe or faceted model has none; export the part as a solid or surface model)",
        ));
    }
    Ok(CadModel {
        format: CadFormat::Step {
            schemas: table.schemas.clone(),
            unit: unit_name,
        },
        faces,
    })
}

struct Graph<'a> {
    table: &'a Table,
    /// mm per file length unit.
    mm: f64,
    /// radians per file plane-angle unit.
    rad: f64,
}

type R<T> = Result<T, CadError>;

fn bad(inst: &Instance, message: impl std::fmt::Display) -> CadError {
    CadError::at(
        inst.line,
        format!("#{} {}: {message}", inst.id, inst.type_name()),
    )
}

impl<'a> Graph<'a> {
    fn get(&self, id: u64, from: &Instance) -> R<&'a Instance> {
        self.table.instances.get(&id).ok_or_else(|| {
            bad(
                from,
                format!("refers to #{id}, which the file does not define"),
            )
        })
    }

    fn deref(&self, v: &Value, from: &Instance, what: &str) -> R<&'a Instance> {
        match v {
            Value::Ref(id) => self.get(*id, from),
            _ => Err(bad(
                from,
                format!("its {what} is not a reference to an entity"),
            )),
        }
    }

    /// The parameters of record `name` of `inst`, at least `n` of them.
    fn params<'b>(&self, inst: &'b Instance, name: &str, n: usize) -> R<&'b [Value]> {
        let r: &Record = inst
            .record(name)
            .ok_or_else(|| bad(inst, format!("is not a {name}")))?;
        if r.params.len() < n {
            return Err(bad(
                inst,
                format!("has {} parameters, {name} has {n}", r.params.len()),
            ));
        }
        Ok(&r.params)
    }

    fn point(&self, v: &Value, from: &Instance) -> R<[f64; 3]> {
        let p = self.deref(v, from, "point")?;
        let c = self.params(p, "CARTESIAN_POINT", 2)?;
        let xyz = reals(&c[1], p, "coordinates")?;
        match xyz.as_slice() {
            [x, y, z] => Ok([x * self.mm, y * self.mm, z * self.mm]),
            _ => Err(bad(p, "is not a point in 3D (three coordinates)")),
        }
    }

    fn direction(&self, v: &Value, from: &Instance) -> R<[f64; 3]> {
        let d = self.deref(v, from, "direction")?;
        let r = self.params(d, "DIRECTION", 2)?;
        match reals(&r[1], d, "direction ratios")?.as_slice() {
            [x, y, z] => {
                unit([*x, *y, *z]).ok_or_else(|| bad(d, "is a zero or infinite direction"))
            }
            _ => Err(bad(d, "is not a direction in 3D")),
        }
    }

    fn optional_direction(&self, v: &Value, from: &Instance) -> R<Option<[f64; 3]>> {
        match v {
            Value::Null => Ok(None),
            v => self.direction(v, from).map(Some),
        }
    }

    fn placement(&self, v: &Value, from: &Instance) -> R<Frame> {
        let a = self.deref(v, from, "position")?;
        let p = self.params(a, "AXIS2_PLACEMENT_3D", 4)?;
        let origin = self.point(&p[1], a)?;
        let axis = self.optional_direction(&p[2], a)?;
        let reference = self.optional_direction(&p[3], a)?;
        Frame::new(origin, axis, reference).ok_or_else(|| bad(a, "its axes do not make a frame"))
    }

    fn length(&self, v: &Value, inst: &Instance, what: &str) -> R<f64> {
        let x = real(v, inst, what)? * self.mm;
        match x > 0.0 && x.is_finite() {
            true => Ok(x),
            false => Err(bad(
                inst,
                format!("its {what} {x} is not a positive length"),
            )),
        }
    }

    /// One ADVANCED_FACE.
    fn face(&self, inst: &Instance, number: usize) -> R<Face> {
        let p = self.params(inst, "ADVANCED_FACE", 4)?;
        let surface_inst = self.deref(&p[2], inst, "face geometry")?;
        let surface = self.surface(surface_inst)?;
        let same_sense = logical(&p[3], inst, "same_sense")?;
        let mut loops = Vec::new();
        for b in list(&p[1], inst, "bounds")? {
            let bound = self.deref(b, inst, "bound")?;
            if let Some(l) = self.bound(bound)? {
                loops.push(l);
            }
        }
        let trim = Trim::new(&surface, same_sense, loops).map_err(|m| bad(inst, m))?;
        Ok(Face {
            number,
            id: inst.id,
            line: inst.line,
            geometry: Geometry::Surface(surface),
            same_sense,
            trim: Some(trim),
        })
    }

    fn surface(&self, s: &Instance) -> R<Surface> {
        let name = s.records.first().map_or("", |r| r.name.as_str());
        if s.records.len() == 1 {
            let p = &s.records[0].params;
            let need = |n: usize| self.params(s, name, n);
            return match name {
                "PLANE" => Ok(Surface::Plane(self.placement(&need(2)?[1], s)?)),
                "CYLINDRICAL_SURFACE" => Ok(Surface::Cylinder {
                    frame: self.placement(&need(3)?[1], s)?,
                    radius: self.length(&p[2], s, "radius")?,
                }),
                "SPHERICAL_SURFACE" => Ok(Surface::Sphere {
                    frame: self.placement(&need(3)?[1], s)?,
                    radius: self.length(&p[2], s, "radius")?,
                }),
                "CONICAL_SURFACE" => {
                    let p = need(4)?;
                    let semi_angle = real(&p[3], s, "semi_angle")? * self.rad;
                    let radius = real(&p[2], s, "radius")? * self.mm;
                    let ok = semi_angle.abs() < std::f64::consts::FRAC_PI_2 && radius >= 0.0;
                    if !ok || !radius.is_finite() {
                        return Err(bad(s, "its radius or semi-angle is out of range"));
                    }
                    Ok(Surface::Cone {
                        frame: self.placement(&p[1], s)?,
                        radius,
                        semi_angle,
                    })
                }
                "B_SPLINE_SURFACE_WITH_KNOTS" => {
                    let p = need(13)?;
                    let nurbs = self.spline_surface(s, &p[1..8], &p[8..12], None)?;
                    Ok(Surface::Nurbs(Box::new(nurbs)))
                }
                _ => Err(unsupported(s)),
            };
        }
        // The complex B-spline: B_SPLINE_SURFACE(degrees, points, form,
        // closed, closed, self_intersect), B_SPLINE_SURFACE_WITH_KNOTS(mults,
        // mults, knots, knots, spec), RATIONAL_B_SPLINE_SURFACE(weights).
        match (
            s.record("B_SPLINE_SURFACE"),
            s.record("B_SPLINE_SURFACE_WITH_KNOTS"),
        ) {
            (Some(b), Some(k)) if b.params.len() >= 7 && k.params.len() >= 4 => {
                let weights = s
                    .record("RATIONAL_B_SPLINE_SURFACE")
                    .map(|r| r.params.first());
                let weights = match weights {
                    Some(Some(w)) => Some(w),
                    Some(None) => return Err(bad(s, "its rational part has no weights")),
                    None => None,
                };
                let nurbs = self.spline_surface(s, &b.params[..7], &k.params[..4], weights)?;
                Ok(Surface::Nurbs(Box::new(nurbs)))
            }
            _ => Err(unsupported(s)),
        }
    }

    /// A B-spline surface from its B_SPLINE_SURFACE parameters `b` (u
    /// degree, v degree, control points, ...), its knot parameters `k` (u
    /// and v multiplicities, u and v knots) and its weights.
    fn spline_surface(
        &self,
        s: &Instance,
        b: &[Value],
        k: &[Value],
        w: Option<&Value>,
    ) -> R<Nurbs> {
        let degree = |v: &Value, what: &str| -> R<usize> {
            let d = integer(v, s, what)?;
            match (1..=MAX_DEGREE as i64).contains(&d) {
                true => Ok(d as usize),
                false => Err(bad(
                    s,
                    format!("its {what} {d} is not within 1 to {MAX_DEGREE}"),
                )),
            }
        };
        let (p, q) = (degree(&b[0], "u degree")?, degree(&b[1], "v degree")?);
        let rows = list(&b[2], s, "control points")?;
        let ncv = match rows.first() {
            Some(row) => list(row, s, "control points")?.len(),
            None => 0,
        };
        let mut control = Vec::with_capacity(rows.len() * ncv);
        for row in rows {
            let row = list(row, s, "control points")?;
            if row.len() != ncv {
                return Err(bad(s, "its rows of control points differ in length"));
            }
            for c in row {
                control.push(self.point(c, s)?);
            }
        }
        let knots_u = knot_vector(s, p, rows.len(), &k[0], &k[2], "u")?;
        let knots_v = knot_vector(s, q, ncv, &k[1], &k[3], "v")?;
        let weights = match w {
            None => None,
            Some(w) => {
                let mut out = Vec::with_capacity(control.len());
                for row in list(w, s, "weights")? {
                    out.extend(reals(row, s, "weights")?);
                }
                if out.len() != control.len() || out.iter().any(|w| !(*w > 0.0 && w.is_finite())) {
                    return Err(bad(
                        s,
                        "its weights are not one positive number per control point",
                    ));
                }
                Some(out)
            }
        };
        Ok(Nurbs {
            knots_u,
            knots_v,
            control,
            weights,
        })
    }

    /// A FACE_BOUND / FACE_OUTER_BOUND's loop as a polyline in its sense
    /// (`None` for a VERTEX_LOOP: a point bounds nothing).
    fn bound(&self, b: &Instance) -> R<Option<Loop>> {
        let (outer, p) = match b.record("FACE_OUTER_BOUND") {
            Some(_) => (true, self.params(b, "FACE_OUTER_BOUND", 3)?),
            None => (false, self.params(b, "FACE_BOUND", 3)?),
        };
        let orientation = logical(&p[2], b, "orientation")?;
        let l = self.deref(&p[1], b, "bound")?;
        let mut points = match l.records.first().map(|r| r.name.as_str()) {
            Some("VERTEX_LOOP") => return Ok(None),
            Some("POLY_LOOP") => {
                let p = self.params(l, "POLY_LOOP", 2)?;
                let mut pts = Vec::new();
                for v in list(&p[1], l, "polygon")? {
                    pts.push(self.point(v, l)?);
                }
                pts
            }
            Some("EDGE_LOOP") => self.edge_loop(l)?,
            _ => return Err(unsupported(l)),
        };
        if !orientation {
            points.reverse();
        }
        Ok(Some(Loop { outer, points }))
    }

    fn edge_loop(&self, l: &Instance) -> R<Vec<[f64; 3]>> {
        let p = self.params(l, "EDGE_LOOP", 2)?;
        let mut points: Vec<[f64; 3]> = Vec::new();
        for e in list(&p[1], l, "edge list")? {
            let oriented = self.deref(e, l, "edge")?;
            let mut edge = self.oriented_edge(oriented, 0)?;
            // Each edge starts where the last ended.
            if !points.is_empty() {
                edge.remove(0);
            }
            points.extend(edge);
        }
        Ok(points)
    }

    fn oriented_edge(&self, o: &Instance, depth: usize) -> R<Vec<[f64; 3]>> {
        if depth > MAX_REFERENCE_DEPTH {
            return Err(bad(o, "edges refer to edges too deep"));
        }
        let mut points = match o.records.first().map(|r| r.name.as_str()) {
            Some("ORIENTED_EDGE") => {
                let p = self.params(o, "ORIENTED_EDGE", 5)?;
                let inner = self.deref(&p[3], o, "edge element")?;
                let mut pts = self.oriented_edge(inner, depth + 1)?;
                if !logical(&p[4], o, "orientation")? {
                    pts.reverse();
                }
                return Ok(pts);
            }
            Some("EDGE_CURVE") => self.edge_curve(o)?,
            _ => return Err(unsupported(o)),
        };
        points.dedup();
        Ok(points)
    }

    /// An EDGE_CURVE's points from its start vertex to its end vertex.
    fn edge_curve(&self, e: &Instance) -> R<Vec<[f64; 3]>> {
        let p = self.params(e, "EDGE_CURVE", 5)?;
        let vertex = |v: &Value| -> R<[f64; 3]> {
            let vp = self.deref(v, e, "vertex")?;
            self.point(&self.params(vp, "VERTEX_POINT", 2)?[1], vp)
        };
        let (start, end) = (vertex(&p[1])?, vertex(&p[2])?);
        let closed = p[1] == p[2];
        let same_sense = logical(&p[4], e, "same_sense")?;
        let curve = self.deref(&p[3], e, "edge geometry")?;
        let mut pts = self.curve_points(curve, start, end, closed, same_sense, 0)?;
        // The polyline runs exactly between the vertices.
        if let Some(first) = pts.first_mut() {
            *first = start;
        }
        if let Some(last) = pts.last_mut() {
            *last = end;
        }
        Ok(pts)
    }

    fn curve_points(
        &self,
        c: &Instance,
        start: [f64; 3],
        end: [f64; 3],
        closed: bool,
        sense: bool,
        depth: usize,
    ) -> R<Vec<[f64; 3]>> {
        if depth > MAX_REFERENCE_DEPTH {
            return Err(bad(c, "curves refer to curves too deep"));
        }
        let name = c.records.first().map_or("", |r| r.name.as_str());
        if c.records.len() > 1 {
            return match c.record("B_SPLINE_CURVE_WITH_KNOTS") {
                Some(_) => Ok(self.spline_curve(c)?.between(start, end, closed, sense)),
                None => Err(unsupported(c)),
            };
        }
        match name {
            "LINE" => Ok(vec![start, end]),
            "CIRCLE" => {
                let p = self.params(c, "CIRCLE", 3)?;
                let frame = self.placement(&p[1], c)?;
                let r = self.length(&p[2], c, "radius")?;
                Ok(conic(&frame, r, r, start, end, closed, sense))
            }
            "ELLIPSE" => {
                let p = self.params(c, "ELLIPSE", 4)?;
                let frame = self.placement(&p[1], c)?;
                let (a, b) = (
                    self.length(&p[2], c, "semi_axis_1")?,
                    self.length(&p[3], c, "semi_axis_2")?,
                );
                Ok(conic(&frame, a, b, start, end, closed, sense))
            }
            "POLYLINE" => {
                let p = self.params(c, "POLYLINE", 2)?;
                let mut pts = Vec::new();
                for v in list(&p[1], c, "points")? {
                    pts.push(self.point(v, c)?);
                }
                if !sense {
                    pts.reverse();
                }
                Ok(pts)
            }
            "B_SPLINE_CURVE_WITH_KNOTS" => {
                Ok(self.spline_curve(c)?.between(start, end, closed, sense))
            }
            "SURFACE_CURVE" | "SEAM_CURVE" | "INTERSECTION_CURVE" => {
                let p = self.params(c, name, 2)?;
                let inner = self.deref(&p[1], c, "curve_3d")?;
                self.curve_points(inner, start, end, closed, sense, depth + 1)
            }
            _ => Err(unsupported(c)),
        }
    }

    fn spline_curve(&self, c: &Instance) -> R<SplineCurve> {
        let (b, k, w) = match c.records.len() {
            1 => {
                let p = self.params(c, "B_SPLINE_CURVE_WITH_KNOTS", 9)?;
                (&p[1..6], &p[6..8], None)
            }
            _ => {
                let b = self.params(c, "B_SPLINE_CURVE", 5)?;
                let k = self.params(c, "B_SPLINE_CURVE_WITH_KNOTS", 2)?;
                let w = c
                    .record("RATIONAL_B_SPLINE_CURVE")
                    .and_then(|r| r.params.first());
                (&b[..5], &k[..2], w)
            }
        };
        let d = integer(&b[0], c, "degree")?;
        if !(1..=MAX_DEGREE as i64).contains(&d) {
            return Err(bad(
                c,
                format!("its degree {d} is not within 1 to {MAX_DEGREE}"),
            ));
        }
        let mut control = Vec::new();
        for v in list(&b[1], c, "control points")? {
            control.push(self.point(v, c)?);
        }
        let knots = knot_vector(c, d as usize, control.len(), &k[0], &k[1], "")?;
        let weights = match w {
            Some(w) => {
                let w = reals(w, c, "weights")?;
                if w.len() != control.len() || w.iter().any(|x| !(*x > 0.0 && x.is_finite())) {
                    return Err(bad(
                        c,
                        "its weights are not one positive number per control point",
                    ));
                }
                w
            }
            None => vec![1.0; control.len()],
        };
        Ok(SplineCurve {
            knots,
            control,
            weights,
        })
    }

    /// mm per length unit of the file, from the units its contexts assign
    /// (GLOBAL_UNIT_ASSIGNED_CONTEXT), and the unit's name.
    fn length_unit(&self) -> R<(f64, String)> {
        let mut found: Vec<(f64, String, &Instance)> = Vec::new();
        for u in self.assigned_units("LENGTH_UNIT") {
            let (mm, name) = self.unit_factor(u, 0, true)?;
            if !found.iter().any(|(f, _, _)| (f / mm - 1.0).abs() < 1e-12) {
                found.push((mm, name, u));
            }
        }
        match found.as_slice() {
            [] => Ok((1.0, "mm (the file assigns no length unit)".into())),
            [(mm, name, _)] => Ok((*mm, name.clone())),
            [(_, a, ua), (_, b, ub), ..] => Err(CadError::at(
                ub.line,
                format!(
                    "the file's contexts assign two length units, {a} (#{}, line {}) and {b} \
                     (#{}); freeformd reads a file with one",
                    ua.id, ua.line, ub.id
                ),
            )),
        }
    }

    fn angle_unit(&self) -> R<f64> {
        match self.assigned_units("PLANE_ANGLE_UNIT").first() {
            Some(u) => Ok(self.unit_factor(u, 0, false)?.0),
            None => Ok(1.0),
        }
    }

    /// The unit instances of kind `kind` the contexts assign.
    fn assigned_units(&self, kind: &str) -> Vec<&'a Instance> {
        let mut out = Vec::new();
        for id in &self.table.order {
            let Some(ctx) = self.table.instances.get(id) else {
                continue;
            };
            let Some(r) = ctx.record("GLOBAL_UNIT_ASSIGNED_CONTEXT") else {
                continue;
            };
            let Some(Value::List(units)) = r.params.first() else {
                continue;
            };
            for u in units {
                if let Value::Ref(uid) = u {
                    if let Some(unit) = self.table.instances.get(uid) {
                        if unit.record(kind).is_some()
                            && !out.iter().any(|o: &&Instance| o.id == unit.id)
                        {
                            out.push(unit);
                        }
                    }
                }
            }
        }
        out
    }

    /// mm (length) or radians (angle) per unit `u`, and its name.
    fn unit_factor(&self, u: &Instance, depth: usize, length: bool) -> R<(f64, String)> {
        if depth > 4 {
            return Err(bad(u, "its conversions refer to each other too deep"));
        }
        if let Some(si) = u.record("SI_UNIT") {
            let prefix = match si.params.first() {
                Some(Value::Enumeration(p)) => Some(p.as_str()),
                _ => None,
            };
            let name = match si.params.get(1) {
                Some(Value::Enumeration(n)) => n.as_str(),
                _ => return Err(bad(u, "its SI_UNIT has no unit name")),
            };
            let scale = match prefix {
                None => 1.0,
                Some(p) => {
                    si_prefix(p).ok_or_else(|| bad(u, format!("the SI prefix .{p}. is unknown")))?
                }
            };
            return match (name, length) {
                ("METRE", true) => {
                    let mm = scale * 1e3;
                    let shown = match prefix {
                        Some("MILLI") => "mm".to_string(),
                        Some(p) => format!("{}metre ({mm} mm)", p.to_lowercase()),
                        None => "metre (1000 mm)".to_string(),
                    };
                    Ok((mm, shown))
                }
                ("RADIAN", false) => Ok((scale, "radian".into())),
                _ => Err(bad(
                    u,
                    format!(
                        "its unit .{name}. is not a {}",
                        if length { "length" } else { "plane angle" }
                    ),
                )),
            };
        }
        if let Some(c) = u.record("CONVERSION_BASED_UNIT") {
            let name = match c.params.first() {
                Some(Value::Str(s)) => s.clone(),
                _ => String::new(),
            };
            let m = self.deref(
                c.params.get(1).unwrap_or(&Value::Null),
                u,
                "conversion factor",
            )?;
            let p = m
                .records
                .first()
                .filter(|r| r.params.len() >= 2)
                .ok_or_else(|| bad(m, "is not a measure with its unit"))?;
            let value = real(&p.params[0], m, "value")?;
            let base = self.deref(&p.params[1], m, "unit")?;
            let (factor, _) = self.unit_factor(base, depth + 1, length)?;
            let f = value * factor;
            if !(f > 0.0 && f.is_finite()) {
                return Err(bad(u, "its conversion factor is not a positive number"));
            }
            let shown = match length {
                true => format!("{} ({} mm)", name.to_lowercase(), f),
                false => name.to_lowercase(),
            };
            return Ok((f, shown));
        }
        Err(unsupported(u))
    }
}
