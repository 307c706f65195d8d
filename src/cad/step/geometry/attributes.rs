//! Typed reads of an entity's attributes (a list, a real, an integer, a
//! logical), each refusal naming the instance, its line and what was
//! expected; the SI prefixes of a length unit.

use super::*;

pub(super) fn si_prefix(p: &str) -> Option<f64> {
    Some(match p {
        "EXA" => 1e18,
        "PETA" => 1e15,
        "TERA" => 1e12,
        "GIGA" => 1e9,
        "MEGA" => 1e6,
        "KILO" => 1e3,
        "HECTO" => 1e2,
        "DECA" => 1e1,
        "DECI" => 1e-1,
        "CENTI" => 1e-2,
        "MILLI" => 1e-3,
        "MICRO" => 1e-6,
        "NANO" => 1e-9,
        "PICO" => 1e-12,
        "FEMTO" => 1e-15,
        "ATTO" => 1e-18,
        _ => return None,
    })
}

pub(super) fn unsupported(inst: &Instance) -> CadError {
    CadError::at(
        inst.line,
        format!(
            "#{} {} is not an entity freeformd reads (faces on PLANE, CYLINDRICAL_SURFACE, \
             CONICAL_SURFACE, SPHERICAL_SURFACE and B_SPLINE_SURFACE_WITH_KNOTS, bounded by \
             LINE, CIRCLE, ELLIPSE, POLYLINE and B_SPLINE_CURVE_WITH_KNOTS edges)",
            inst.id,
            inst.type_name()
        ),
    )
}

pub(super) fn list<'v>(v: &'v Value, inst: &Instance, what: &str) -> R<&'v [Value]> {
    match v {
        Value::List(items) => Ok(items),
        _ => Err(bad(inst, format!("its {what} is not a list"))),
    }
}

pub(super) fn real(v: &Value, inst: &Instance, what: &str) -> R<f64> {
    match v {
        Value::Real(x) => Ok(*x),
        Value::Integer(i) => Ok(*i as f64),
        Value::Typed(_, inner) => real(inner, inst, what),
        _ => Err(bad(inst, format!("its {what} is not a number"))),
    }
}

pub(super) fn reals(v: &Value, inst: &Instance, what: &str) -> R<Vec<f64>> {
    list(v, inst, what)?
        .iter()
        .map(|x| real(x, inst, what))
        .collect()
}

pub(super) fn integer(v: &Value, inst: &Instance, what: &str) -> R<i64> {
    match v {
        Value::Integer(i) => Ok(*i),
        _ => Err(bad(inst, format!("its {what} is not an integer"))),
    }
}

pub(super) fn logical(v: &Value, inst: &Instance, what: &str) -> R<bool> {
    match v {
        Value::Enumeration(e) if e == "T" => Ok(true),
        Value::Enumeration(e) if e == "F" => Ok(false),
        _ => Err(bad(inst, format!("its {what} is not .T. or .F."))),
    }
}
