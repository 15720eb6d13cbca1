//! Conversions between the host's units (`f64` micrometres and seconds) and the
//! wire's (`i32` nm, `u32` nm/s, `u64` us).
//!
//! Owns rounding and range checks only; it knows nothing of axes or limits, which
//! the controller enforces. A value that does not fit the wire type is a typed
//! error, never a panic or a silent clamp.

use std::time::Duration;

/// Nanometres per micrometre.
const NM_PER_UM: f64 = 1000.0;

/// Longest duration accepted from the host API, seconds (about 11.6 days):
/// long enough for any wait, short enough that `Duration` arithmetic cannot overflow.
pub const MAX_DURATION_S: f64 = 1.0e6;

/// Why a host-unit value cannot be sent.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum UnitError {
    /// NaN or infinite.
    #[error("{what} must be a finite number, got {value}")]
    NotFinite {
        /// Which input (e.g. "piezo target").
        what: &'static str,
        /// The value given.
        value: f64,
    },
    /// Zero or negative where only a positive value makes sense.
    #[error("{what} must be above zero, got {value}")]
    NotPositive {
        /// Which input.
        what: &'static str,
        /// The value given.
        value: f64,
    },
    /// Outside what the wire type can carry.
    #[error("{what} of {value} {unit} is outside the representable range {min}..={max} {unit}")]
    Unrepresentable {
        /// Which input.
        what: &'static str,
        /// The value given.
        value: f64,
        /// Smallest representable value, in `unit`.
        min: f64,
        /// Largest representable value, in `unit`.
        max: f64,
        /// Unit of `value`, `min` and `max`.
        unit: &'static str,
    },
}

/// Micrometres to wire nanometres, rounded to the nearest nm.
pub fn um_to_nm(what: &'static str, value_um: f64) -> Result<i32, UnitError> {
    if !value_um.is_finite() {
        return Err(UnitError::NotFinite {
            what,
            value: value_um,
        });
    }
    let nm = (value_um * NM_PER_UM).round();
    if nm < f64::from(i32::MIN) || nm > f64::from(i32::MAX) {
        return Err(UnitError::Unrepresentable {
            what,
            value: value_um,
            min: f64::from(i32::MIN) / NM_PER_UM,
            max: f64::from(i32::MAX) / NM_PER_UM,
            unit: "um",
        });
    }
    // In range and integral after the check above, so the cast is exact.
    Ok(nm as i32)
}

/// Wire nanometres to micrometres (exact: every i32 is an f64).
pub fn nm_to_um(value_nm: i32) -> f64 {
    f64::from(value_nm) / NM_PER_UM
}

/// Micrometres per second to wire nm/s, rounded; must be at least 1 nm/s.
pub fn um_per_s_to_nm_per_s(what: &'static str, value_um_per_s: f64) -> Result<u32, UnitError> {
    if !value_um_per_s.is_finite() {
        return Err(UnitError::NotFinite {
            what,
            value: value_um_per_s,
        });
    }
    if value_um_per_s <= 0.0 {
        return Err(UnitError::NotPositive {
            what,
            value: value_um_per_s,
        });
    }
    let nm_per_s = (value_um_per_s * NM_PER_UM).round();
    if nm_per_s < 1.0 || nm_per_s > f64::from(u32::MAX) {
        return Err(UnitError::Unrepresentable {
            what,
            value: value_um_per_s,
            min: 1.0 / NM_PER_UM,
            max: f64::from(u32::MAX) / NM_PER_UM,
            unit: "um/s",
        });
    }
    Ok(nm_per_s as u32)
}

/// Wire nm/s to micrometres per second.
pub fn nm_per_s_to_um_per_s(value_nm_per_s: u32) -> f64 {
    f64::from(value_nm_per_s) / NM_PER_UM
}

/// Wire picometres to micrometres.
pub fn pm_to_um(value_pm: u32) -> f64 {
    f64::from(value_pm) / 1.0e6
}

/// Wire microseconds to seconds.
pub fn us_to_s(value_us: u64) -> f64 {
    // Precision loss only beyond 2^53 us (285 years of uptime).
    value_us as f64 / 1.0e6
}

/// Seconds to a [`Duration`]; must be finite, above zero and at most [`MAX_DURATION_S`].
pub fn seconds(what: &'static str, value_s: f64) -> Result<Duration, UnitError> {
    if !value_s.is_finite() {
        return Err(UnitError::NotFinite {
            what,
            value: value_s,
        });
    }
    if value_s <= 0.0 {
        return Err(UnitError::NotPositive {
            what,
            value: value_s,
        });
    }
    if value_s > MAX_DURATION_S {
        return Err(UnitError::Unrepresentable {
            what,
            value: value_s,
            min: 0.0,
            max: MAX_DURATION_S,
            unit: "s",
        });
    }
    Ok(Duration::from_secs_f64(value_s))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn um_to_nm_rounds_to_nearest() {
        assert_eq!(um_to_nm("x", 50.0), Ok(50_000));
        assert_eq!(um_to_nm("x", -250.0), Ok(-250_000));
        assert_eq!(um_to_nm("x", 0.0004), Ok(0));
        assert_eq!(um_to_nm("x", 0.0006), Ok(1));
        assert_eq!(um_to_nm("x", -0.0006), Ok(-1));
        assert_eq!(um_to_nm("x", 12.3456), Ok(12_346));
        // Halves round away from zero.
        assert_eq!(um_to_nm("x", 0.0015), Ok(2));
        assert_eq!(um_to_nm("x", -0.0015), Ok(-2));
    }

    #[test]
    fn um_to_nm_edges_of_i32() {
        assert_eq!(um_to_nm("x", 2_147_483.647), Ok(i32::MAX));
        assert_eq!(um_to_nm("x", -2_147_483.648), Ok(i32::MIN));
        assert!(matches!(
            um_to_nm("x", 2_147_483.648),
            Err(UnitError::Unrepresentable { unit: "um", .. })
        ));
        assert!(matches!(
            um_to_nm("x", -2_147_483.649),
            Err(UnitError::Unrepresentable { .. })
        ));
        assert!(matches!(
            um_to_nm("x", 1e300),
            Err(UnitError::Unrepresentable { .. })
        ));
    }

    #[test]
    fn um_to_nm_rejects_non_finite() {
        for v in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            assert!(matches!(
                um_to_nm("piezo target", v),
                Err(UnitError::NotFinite {
                    what: "piezo target",
                    ..
                })
            ));
        }
    }

    #[test]
    fn nm_round_trips_through_um() {
        for nm in [0, 1, -1, 40, 12_500_000, 25_000_000, i32::MAX, i32::MIN] {
            assert_eq!(um_to_nm("x", nm_to_um(nm)), Ok(nm));
        }
    }

    #[test]
    fn speed_conversion() {
        assert_eq!(um_per_s_to_nm_per_s("s", 2900.0), Ok(2_900_000));
        assert_eq!(um_per_s_to_nm_per_s("s", 0.001), Ok(1));
        assert_eq!(um_per_s_to_nm_per_s("s", 4_294_967.295), Ok(u32::MAX));
        assert!(matches!(
            um_per_s_to_nm_per_s("s", 0.0),
            Err(UnitError::NotPositive { .. })
        ));
        assert!(matches!(
            um_per_s_to_nm_per_s("s", -3.0),
            Err(UnitError::NotPositive { .. })
        ));
        assert!(matches!(
            um_per_s_to_nm_per_s("s", 0.0004),
            Err(UnitError::Unrepresentable { .. })
        ));
        assert!(matches!(
            um_per_s_to_nm_per_s("s", 4_294_967.296),
            Err(UnitError::Unrepresentable { .. })
        ));
        assert!(matches!(
            um_per_s_to_nm_per_s("s", f64::NAN),
            Err(UnitError::NotFinite { .. })
        ));
        assert_eq!(nm_per_s_to_um_per_s(2_900_000), 2900.0);
    }

    #[test]
    fn seconds_conversion() {
        assert_eq!(seconds("t", 0.1), Ok(Duration::from_millis(100)));
        assert_eq!(seconds("t", 2.5), Ok(Duration::from_millis(2500)));
        assert!(matches!(
            seconds("t", 0.0),
            Err(UnitError::NotPositive { .. })
        ));
        assert!(matches!(
            seconds("t", f64::INFINITY),
            Err(UnitError::NotFinite { .. })
        ));
        assert!(matches!(
            seconds("t", 2.0e6),
            Err(UnitError::Unrepresentable { .. })
        ));
        assert_eq!(us_to_s(1_500_000), 1.5);
        assert_eq!(pm_to_um(95_367), 0.095367);
    }

    #[test]
    fn error_messages_name_the_input() {
        let e = um_to_nm("manipulator target", f64::NAN).unwrap_err();
        assert_eq!(
            e.to_string(),
            "manipulator target must be a finite number, got NaN"
        );
        let e = um_per_s_to_nm_per_s("piezo speed", -1.0).unwrap_err();
        assert_eq!(e.to_string(), "piezo speed must be above zero, got -1");
    }
}
