//! Moves over the pty land where and when the controller's profiles say.

use zfocus::stage::{SerialStage, Stage};
use zfocus_firmware::{ControllerConfig, Duration};
use zfocus_protocol::{Answer, Axis, AxisSelect, Command};

use crate::support::Bench;

#[test]
fn issue2_piezo_move_to_50um_reads_back_within_5nm() {
    let mut bench = Bench::new();
    let ack = bench.link.request(Command::MoveTo {
        axis: Axis::Piezo,
        position_nm: 50_000,
    });
    assert_eq!(ack.ok(), Some(Answer::Ack));
    let (status, _) = bench.settle(
        Axis::Piezo,
        Duration::from_millis(1),
        Duration::from_millis(500),
    );
    let piezo = status.axes[Axis::Piezo.index()].expect("piezo present");
    assert_eq!(piezo.target_nm, 50_000);
    assert!(
        (piezo.position_nm - 50_000).abs() <= 5,
        "readback {} nm",
        piezo.position_nm
    );
    let truth = bench.rig.truth();
    assert!(
        (truth.piezo_nm - 50_000.0).abs() <= 5.0,
        "true position {} nm",
        truth.piezo_nm
    );
}

#[test]
fn issue2_manipulator_1mm_move_takes_the_profile_time() {
    let mut bench = Bench::new();
    let cfg = ControllerConfig::default_rig().stepper;
    let start = bench.status().axes[Axis::Manipulator.index()].expect("manipulator");
    assert!(start.homed && !start.moving);
    let steps_before = bench.rig.truth().motor_steps;

    let t0 = bench.rig.now();
    let ack = bench.link.request(Command::MoveBy {
        axis: Axis::Manipulator,
        delta_nm: 1_000_000,
    });
    assert_eq!(ack.ok(), Some(Answer::Ack));
    let step = Duration::from_micros(500);
    let (status, t_done) = bench.settle(Axis::Manipulator, step, Duration::from_millis(2_000));

    // Trapezoid: d >= v^2/a, so t = d/v + v/a.
    let d = 1_000_000.0;
    let v = f64::from(cfg.default_speed_nm_per_s);
    let a = f64::from(cfg.accel_nm_per_s2);
    assert!(d >= v * v / a);
    let predicted_us = (d / v + v / a) * 1e6;
    let took_us = (t_done.as_micros() - t0.as_micros()) as f64;
    assert!(
        (took_us - predicted_us).abs() <= 1_000.0,
        "took {took_us} us, profile predicts {predicted_us} us"
    );
    let axis = status.axes[Axis::Manipulator.index()].expect("manipulator");
    assert_eq!(axis.position_nm - start.position_nm, 1_000_000);
    assert_eq!(bench.rig.truth().motor_steps - steps_before, 25_000);
    assert_eq!(
        bench.rig.truth().steps.overspeed,
        0,
        "the motor followed every step"
    );
}

#[test]
fn issue2_stage_trait_moves_both_axes_and_reports_in_micrometres() {
    let Bench { rig, link } = Bench::new();
    let mut stage = SerialStage::new(link);
    stage.move_to(Axis::Piezo, 12.5).expect("piezo move");
    stage
        .move_by(Axis::Manipulator, -250.0)
        .expect("manipulator move");
    for _ in 0..400 {
        rig.advance(Duration::from_millis(1));
        let s = stage.status().expect("status");
        if Axis::ALL
            .iter()
            .all(|&a| s.axis(a).is_some_and(|x| !x.moving))
        {
            break;
        }
    }
    let s = stage.wait_settled(AxisSelect::All, 1.0).expect("settled");
    let piezo = s.axis(Axis::Piezo).expect("piezo");
    assert!(
        (piezo.position_um - 12.5).abs() <= 0.005,
        "piezo at {} um",
        piezo.position_um
    );
    let manip = s.axis(Axis::Manipulator).expect("manipulator");
    assert!(
        (manip.position_um - 12_250.0).abs() < 1e-9,
        "manipulator at {} um",
        manip.position_um
    );
}
