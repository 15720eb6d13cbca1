//! The host's link and stage against the real controller firmware on the simulated
//! rig, over its pseudo-terminal.

use std::time::Duration;

use zfocus::{Axis, AxisSelect, Event, Link, LinkConfig, SerialStage, Stage, StageError};
use zfocus_hil_sim::{FaultRates, LinkFaults, SimConfig};
use zfocus_protocol::ErrorCode;

#[test]
fn piezo_settles_at_50_um_and_reports_move_done() {
    let sim = zfocus::sim::SimSession::stepped().expect("rig");
    let rig = sim.rig();
    let mut stage = sim.stage().expect("open");
    stage.move_to(Axis::Piezo, 50.0).expect("move");
    let status = stage
        .wait_settled(AxisSelect::One(Axis::Piezo), 2.0)
        .expect("settles");
    let piezo = status.axis(Axis::Piezo).expect("piezo");
    assert!(
        (piezo.position_um - 50.0).abs() <= 0.005,
        "read back {} um",
        piezo.position_um
    );
    assert_eq!(piezo.target_um, 50.0);
    let truth = rig.truth();
    assert!(
        (truth.piezo_nm - 50_000.0).abs() <= 5.0,
        "true position {} nm",
        truth.piezo_nm
    );
    // wait_settled polls until `moving` drops, which the firmware does when it
    // queues MoveDone; the event may still be in flight, so give it a moment.
    stage.link().pump(Duration::from_millis(50)).expect("pump");
    let events = stage.take_events();
    assert!(
        events.iter().any(|e| matches!(
            e,
            Event::MoveDone {
                axis: Axis::Piezo,
                ..
            }
        )),
        "{events:?}"
    );
    drop(stage);
    sim.shutdown();
}

#[test]
fn soft_limit_refusal_moves_nothing() {
    let sim = zfocus::sim::SimSession::spawn(SimConfig::stepped()).expect("rig");
    let rig = sim.rig();
    let mut stage = SerialStage::open(rig.port_path()).expect("open");
    let before = stage.status().expect("status");
    let err = stage
        .move_to(Axis::Manipulator, 25_000.04)
        .expect_err("past the limit");
    assert!(
        matches!(
            err,
            StageError::Refused {
                code: ErrorCode::OutOfRange {
                    min_nm: 0,
                    max_nm: 25_000_000
                },
                ..
            }
        ),
        "{err:?}"
    );
    rig.advance(zfocus_firmware::Duration::from_millis(100));
    let after = stage.status().expect("status");
    assert_eq!(
        before
            .axis(Axis::Manipulator)
            .map(|a| (a.position_um, a.target_um)),
        after
            .axis(Axis::Manipulator)
            .map(|a| (a.position_um, a.target_um))
    );
    drop(stage);
    sim.shutdown();
}

#[test]
fn a_lossy_link_never_executes_a_move_twice() {
    // 1% of bytes dropped and 1% corrupted, each way: about one frame in five is
    // lost, so retries happen, and each relative move must still count once.
    let rates = FaultRates {
        drop: 0.01,
        corrupt: 0.01,
        delay: 0.0,
        max_delay_us: 0,
    };
    let config = SimConfig {
        seed: 7,
        link_faults: LinkFaults::both(rates),
        ..SimConfig::stepped()
    };
    let sim = zfocus::sim::SimSession::spawn(config).expect("rig");
    let rig = sim.rig();
    let link_config = LinkConfig::with(Duration::from_millis(50), 12);
    let mut stage = SerialStage::new(open_retrying(rig.port_path(), link_config));
    let start_um = target(&mut stage);
    for _ in 0..20 {
        stage.move_by(Axis::Piezo, 1.0).expect("move by 1 um");
    }
    let end_um = target(&mut stage);
    assert_eq!(end_um - start_um, 20.0);
    let counters = stage.link().counters();
    assert!(
        counters.retransmissions > 0,
        "the faults should have forced retries: {counters:?}"
    );
    drop(stage);
    sim.shutdown();
}

fn open_retrying(path: &str, config: LinkConfig) -> Link {
    // Hello itself can be lost twelve times in a row only with odds of about 1e-9.
    Link::open_with(path, config).expect("open over a lossy link")
}

fn target(stage: &mut SerialStage) -> f64 {
    stage
        .status()
        .expect("status")
        .axis(Axis::Piezo)
        .expect("piezo")
        .target_um
}
