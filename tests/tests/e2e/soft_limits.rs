//! A move outside the soft limits is refused whole: a typed error, and nothing moves.

use zfocus::stage::{SerialStage, Stage, StageError};
use zfocus_firmware::Duration;
use zfocus_protocol::{Axis, Command, ErrorCode};

use crate::support::Bench;

#[test]
fn issue2_moves_past_soft_limits_fail_clearly_and_nothing_moves() {
    let mut bench = Bench::new();
    bench.rig.advance(Duration::from_millis(20));
    let before = bench.rig.truth();
    let status_before = bench.status();

    let refusals = [
        (
            Command::MoveTo {
                axis: Axis::Piezo,
                position_nm: 100_001,
            },
            0,
            100_000,
        ),
        (
            Command::MoveTo {
                axis: Axis::Piezo,
                position_nm: -1,
            },
            0,
            100_000,
        ),
        (
            Command::MoveBy {
                axis: Axis::Manipulator,
                delta_nm: -12_500_001,
            },
            0,
            25_000_000,
        ),
        (
            Command::MoveBy {
                axis: Axis::Manipulator,
                delta_nm: i32::MAX,
            },
            0,
            25_000_000,
        ),
        (
            Command::MoveTo {
                axis: Axis::Manipulator,
                position_nm: 25_000_040,
            },
            0,
            25_000_000,
        ),
    ];
    for (cmd, min_nm, max_nm) in refusals {
        match bench.link.request(cmd) {
            Err(zfocus::LinkError::Controller(ErrorCode::OutOfRange {
                min_nm: lo,
                max_nm: hi,
            })) => {
                assert_eq!((lo, hi), (min_nm, max_nm), "{cmd:?}");
            }
            other => panic!("{cmd:?} answered {other:?}"),
        }
    }
    bench.rig.advance(Duration::from_millis(50));
    let after = bench.rig.truth();
    let status_after = bench.status();
    assert_eq!(after.motor_steps, before.motor_steps, "no microstep");
    assert!(
        (after.piezo_drive_nm - before.piezo_drive_nm).abs() < 1e-9,
        "no DAC change"
    );
    for axis in Axis::ALL {
        let (b, a) = (
            status_before.axes[axis.index()].unwrap(),
            status_after.axes[axis.index()].unwrap(),
        );
        assert_eq!(a.target_nm, b.target_nm, "{axis} target unchanged");
        assert!(!a.moving, "{axis} not moving");
    }

    // The stage API says what was wrong and what the limits are.
    let Bench { rig, link } = bench;
    let mut stage = SerialStage::new(link);
    let err = stage.move_to(Axis::Piezo, 150.0).expect_err("refused");
    assert!(matches!(
        err,
        StageError::Refused {
            code: ErrorCode::OutOfRange { .. },
            ..
        }
    ));
    let text = err.to_string();
    assert!(
        text.contains("150") && text.contains("100"),
        "message names target and limit: {text}"
    );
    drop(rig);
}
