//! A link that corrupts 1% of bytes in both directions: every command completes or fails
//! with a typed error, and no move is executed twice or without being asked.

use zfocus::LinkError;
use zfocus_firmware::Duration;
use zfocus_hil_sim::{FaultRates, LinkFaults, SimConfig};
use zfocus_protocol::{Answer, Axis, Command};

use crate::support::Bench;

const PIEZO_STEP_NM: i32 = 500;
const MANIP_STEP_NM: i32 = 40_000;
const MOVES: usize = 30;

#[derive(Default, Debug)]
struct Tally {
    acked: i64,
    /// Every try was lost: the command may or may not have run, at most once.
    unknown: i64,
}

fn faulty() -> SimConfig {
    let rates = FaultRates {
        corrupt: 0.01,
        ..FaultRates::NONE
    };
    SimConfig {
        seed: 2024,
        link_faults: LinkFaults {
            to_controller: rates,
            to_host: rates,
        },
        ..SimConfig::stepped()
    }
}

#[test]
fn issue2_one_percent_corruption_each_way_never_duplicates_or_invents_a_move() {
    let mut bench = Bench::with(faulty());
    let start = bench.rig.truth();
    let (mut piezo, mut manip) = (Tally::default(), Tally::default());

    for i in 0..MOVES {
        for (axis, delta_nm, tally) in [
            (Axis::Piezo, PIEZO_STEP_NM, &mut piezo),
            (Axis::Manipulator, MANIP_STEP_NM, &mut manip),
        ] {
            match bench.link.request(Command::MoveBy { axis, delta_nm }) {
                Ok(Answer::Ack) => tally.acked += 1,
                Err(LinkError::OutcomeUnknown { .. }) => tally.unknown += 1,
                other => panic!("move {i} of {axis}: untyped or unexpected outcome {other:?}"),
            }
            // Let it finish; status requests may be lost too, which only costs a retry.
            for _ in 0..200 {
                bench.rig.advance(Duration::from_millis(1));
                let moving = bench.rig.controller_status().expect("rig alive").axes[axis.index()]
                    .is_some_and(|a| a.moving);
                if !moving {
                    break;
                }
            }
            let _ = bench.link.request(Command::Heartbeat);
        }
    }
    bench.rig.advance(Duration::from_millis(20));
    let end = bench.rig.truth();

    // Manipulator: microsteps are exact, so count the moves that ran.
    let steps_per_move = i64::from(MANIP_STEP_NM / 40);
    let moved = end.motor_steps - start.motor_steps;
    assert_eq!(moved % steps_per_move, 0, "whole moves only: {moved} steps");
    let ran = moved / steps_per_move;
    assert!(
        ran >= manip.acked && ran <= manip.acked + manip.unknown,
        "manipulator ran {ran} moves; acked {}, unknown {}",
        manip.acked,
        manip.unknown
    );
    // Piezo: the target is exact; the true position is within sensor noise of it.
    let status = bench.rig.controller_status().expect("rig alive");
    let piezo_target = status.axes[Axis::Piezo.index()].expect("piezo").target_nm;
    assert_eq!(piezo_target % PIEZO_STEP_NM, 0);
    let ran = i64::from(piezo_target / PIEZO_STEP_NM);
    assert!(
        ran >= piezo.acked && ran <= piezo.acked + piezo.unknown,
        "piezo ran {ran} moves; acked {}, unknown {}",
        piezo.acked,
        piezo.unknown
    );
    assert!((end.piezo_nm - f64::from(piezo_target)).abs() < 5.0);

    // The faults really happened, and the retransmissions were recognised.
    let sim = bench.rig.link_stats().expect("rig alive");
    let host = bench.link.counters();
    assert!(
        status.link.crc_errors + status.link.bad_frames > 0,
        "controller saw corruption: {:?}",
        status.link
    );
    assert!(host.retransmissions > 0, "host retried: {host:?}");
    assert!(
        status.link.retransmissions > 0,
        "controller answered retries from its cache: {:?}",
        status.link
    );
    // With 5 tries a request is almost never lost outright.
    assert!(
        manip.acked + piezo.acked >= (2 * MOVES as i64) - 2,
        "{piezo:?} {manip:?} {sim:?}"
    );
}
