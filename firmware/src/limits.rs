//! Checks every axis applies before it moves: soft limits and speed bounds, worded as the
//! wire's error codes. Pure functions; no axis state.

use zfocus_protocol::ErrorCode;

/// `target_nm` if it lies within `min_nm..=max_nm`, else `OutOfRange` naming the limits.
pub(crate) fn within(target_nm: i32, min_nm: i32, max_nm: i32) -> Result<i32, ErrorCode> {
    if (min_nm..=max_nm).contains(&target_nm) {
        Ok(target_nm)
    } else {
        Err(ErrorCode::OutOfRange { min_nm, max_nm })
    }
}

/// `base_nm + delta_nm` if it lies within the limits; an `i32` overflow is out of range too.
pub(crate) fn offset_within(
    base_nm: i32,
    delta_nm: i32,
    min_nm: i32,
    max_nm: i32,
) -> Result<i32, ErrorCode> {
    match base_nm.checked_add(delta_nm) {
        Some(t) => within(t, min_nm, max_nm),
        None => Err(ErrorCode::OutOfRange { min_nm, max_nm }),
    }
}

/// `nm_per_s` if it is in `1..=max_nm_per_s`, else `InvalidSpeed`.
pub(crate) fn speed(nm_per_s: u32, max_nm_per_s: u32) -> Result<u32, ErrorCode> {
    if nm_per_s == 0 || nm_per_s > max_nm_per_s {
        Err(ErrorCode::InvalidSpeed { max_nm_per_s })
    } else {
        Ok(nm_per_s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn limits_are_inclusive_and_overflow_is_out_of_range() {
        assert_eq!(within(0, 0, 100), Ok(0));
        assert_eq!(within(100, 0, 100), Ok(100));
        assert_eq!(
            within(101, 0, 100),
            Err(ErrorCode::OutOfRange {
                min_nm: 0,
                max_nm: 100
            })
        );
        assert_eq!(offset_within(50, 50, 0, 100), Ok(100));
        assert_eq!(
            offset_within(50, -51, 0, 100),
            Err(ErrorCode::OutOfRange {
                min_nm: 0,
                max_nm: 100
            })
        );
        assert_eq!(
            offset_within(i32::MAX, 1, 0, i32::MAX),
            Err(ErrorCode::OutOfRange {
                min_nm: 0,
                max_nm: i32::MAX
            })
        );
    }

    #[test]
    fn speed_bounds() {
        assert_eq!(speed(1, 10), Ok(1));
        assert_eq!(speed(10, 10), Ok(10));
        assert_eq!(
            speed(0, 10),
            Err(ErrorCode::InvalidSpeed { max_nm_per_s: 10 })
        );
        assert_eq!(
            speed(11, 10),
            Err(ErrorCode::InvalidSpeed { max_nm_per_s: 10 })
        );
    }
}
