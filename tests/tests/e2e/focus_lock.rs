//! Issue 5 over the pty: the focus lock closes the loop through the controller, and
//! when the host goes silent while locked the piezo holds and the lock is Lost.

use zfocus_firmware::Duration;
use zfocus_protocol::{Answer, Axis, Command, Event, FocusState, LockPhase, MeasurementKind};

use crate::support::Bench;

fn focus_state(b: &mut Bench) -> FocusState {
    match b.link.request(Command::GetFocusState) {
        Ok(Answer::FocusState(f)) => f,
        other => panic!("focus state: {other:?}"),
    }
}

#[test]
fn issue5_host_killed_while_locked_the_piezo_holds_and_the_lock_is_lost() {
    let mut b = Bench::new();
    b.link
        .request(Command::MoveTo {
            axis: Axis::Piezo,
            position_nm: 50_000,
        })
        .unwrap();
    b.settle(
        Axis::Piezo,
        Duration::from_millis(10),
        Duration::from_millis(2000),
    );
    b.link
        .request(Command::FocusLock {
            enable: true,
            target_defocus_nm: 0,
        })
        .unwrap();
    // The object sits 1 um beyond the focal plane when the piezo is at 50 um: the lock
    // must bring the piezo to 49 um. Each frame measures the true defocus at exposure.
    let mut locked_at = None;
    for frame in 0..100 {
        let exposure = b.rig.now();
        let piezo_nm = b.rig.truth().piezo_nm;
        let defocus_nm = piezo_nm - 49_000.0;
        b.rig.advance(Duration::from_millis(2));
        let answer = b.link.request(Command::Measurement {
            frame_time_us: exposure.as_micros(),
            kind: MeasurementKind::Absolute,
            value_nm: defocus_nm.round() as i32,
            variance_nm2: 400.0,
        });
        assert!(
            matches!(answer, Ok(Answer::Ack)),
            "frame {frame}: {answer:?}"
        );
        if locked_at.is_none() && focus_state(&mut b).lock == LockPhase::Locked {
            locked_at = Some(frame);
        }
        b.rig.advance(Duration::from_millis(8));
    }
    let locked_at = locked_at.expect("the lock never locked");
    assert!(locked_at < 10, "locked only at frame {locked_at}");
    let held = b.rig.truth().piezo_nm;
    assert!(
        (held - 49_000.0).abs() < 20.0,
        "piezo at {held} nm, not 49000"
    );

    // The host dies: no more bytes. Two seconds of controller time pass.
    let writes_before = b.rig.truth().dac_writes;
    b.rig.advance(Duration::from_millis(2000));
    let after = b.rig.truth();
    assert!(
        (after.piezo_nm - held).abs() < 1.0,
        "the piezo moved from {held} to {} nm with nobody talking",
        after.piezo_nm
    );
    assert_eq!(
        after.dac_writes, writes_before,
        "the DAC was written during silence"
    );
    // The host comes back: the lock reports Lost, and the event said why.
    let fs = focus_state(&mut b);
    assert_eq!(fs.lock, LockPhase::Lost, "{fs:?}");
    let events = b.link.take_events();
    assert!(
        events.iter().any(|e| matches!(e, Event::FocusLost { .. })),
        "no FocusLost event: {events:?}"
    );
}
