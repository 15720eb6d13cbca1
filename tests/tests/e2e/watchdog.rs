//! The host vanishes mid-move: the controller stops the axis within its watchdog timeout.

use zfocus::link::Link;
use zfocus_firmware::{ControllerConfig, Duration};
use zfocus_protocol::{Answer, Axis, Command, Fault};

use crate::support::{link_config, Bench};

#[test]
fn issue2_host_vanishing_mid_move_stops_the_axis_within_the_timeout() {
    let timeout_us = u64::from(ControllerConfig::default_rig().watchdog_timeout_us);
    let mut bench = Bench::new();
    // 10 mm at 2 mm/s: a five-second move.
    let ack = bench.link.request(Command::MoveBy {
        axis: Axis::Manipulator,
        delta_nm: 10_000_000,
    });
    assert_eq!(ack.ok(), Some(Answer::Ack));
    for _ in 0..10 {
        bench.rig.advance(Duration::from_millis(50));
        assert!(
            bench.status().axes[Axis::Manipulator.index()]
                .unwrap()
                .moving
        );
    }
    let path = bench.rig.port_path().to_owned();
    let last_heard = bench.rig.now();
    drop(bench.link); // the host process is gone

    // Watch the motor from outside: find when it stopped turning.
    let mut last_steps = bench.rig.truth().motor_steps;
    let mut stopped_at = None;
    for _ in 0..300 {
        bench.rig.advance(Duration::from_millis(10));
        let t = bench.rig.truth();
        if t.motor_steps == last_steps && stopped_at.is_none() {
            stopped_at = Some(t.now);
        }
        if t.motor_steps != last_steps {
            assert!(stopped_at.is_none(), "the motor started again");
        }
        last_steps = t.motor_steps;
    }
    let stopped_at = stopped_at.expect("the motor stopped");
    let silent_us = stopped_at.as_micros() - last_heard.as_micros();
    assert!(
        silent_us >= timeout_us,
        "stopped after {silent_us} us of silence, before the timeout"
    );
    assert!(
        silent_us <= timeout_us + 10_000,
        "stopped {silent_us} us after the host vanished"
    );

    // A new host sees a stopped axis, short of its target, with the watchdog fault latched.
    let mut link = Link::open_with(&path, link_config()).expect("reconnects");
    let Ok(Answer::Status(status)) = link.request(Command::GetStatus) else {
        panic!("status")
    };
    let m = status.axes[Axis::Manipulator.index()].unwrap();
    assert!(!m.moving);
    assert!(
        m.position_nm < 22_500_000,
        "stopped short of the target: {}",
        m.position_nm
    );
    assert!(status.faults.contains(Fault::Watchdog), "{status:?}");
    // Moves are refused until the fault is cleared; then they work again.
    let refused = link.request(Command::MoveBy {
        axis: Axis::Manipulator,
        delta_nm: 40,
    });
    assert!(
        matches!(
            refused,
            Err(zfocus::LinkError::Controller(
                zfocus_protocol::ErrorCode::FaultLatched(Fault::Watchdog)
            ))
        ),
        "{refused:?}"
    );
    assert_eq!(link.request(Command::ClearFaults).ok(), Some(Answer::Ack));
    assert_eq!(
        link.request(Command::MoveBy {
            axis: Axis::Manipulator,
            delta_nm: 40
        })
        .ok(),
        Some(Answer::Ack)
    );
}
