//! A scripted controller on a real pty pair, for the link and stage tests.
//!
//! It speaks the wire protocol through `zfocus_protocol` directly and answers each
//! request with whatever its test's handler returns (nothing = the request is
//! lost), so the tests can drop, delay, duplicate or refuse without the simulator.
//! Test-only; panics here are test failures, not input handling.

use std::io::{Read, Write};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use serialport::{SerialPort, TTYPort};
use zfocus_protocol::{
    encode, Answer, Axis, AxisInfo, AxisKind, AxisStatus, ErrorCode, FaultSet, FirmwareVersion,
    FrameDecoder, LinkStats, Reply, Request, RigInfo, Status, ToHost, MAX_FRAME_LEN,
    PROTOCOL_VERSION,
};

/// What the fake does with one request: the messages to send back, in order.
pub(crate) type Handler = Box<dyn FnMut(&Request) -> Vec<Outgoing> + Send>;

/// One thing the fake sends.
pub(crate) enum Outgoing {
    /// An encoded message.
    Msg(ToHost),
    /// Raw bytes (garbage, partial frames).
    Raw(Vec<u8>),
    /// A pause before the next item.
    Sleep(Duration),
}

/// Firmware version the fake reports.
pub(crate) const FAKE_FIRMWARE: FirmwareVersion = FirmwareVersion {
    major: 0,
    minor: 9,
    patch: 3,
};

pub(crate) struct FakeController {
    path: String,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
    received: Arc<Mutex<Vec<Request>>>,
    /// The pair's own slave handle: dropping it while the host still has the path
    /// open makes the master see a hang-up (../shared/FINDINGS.md section 4).
    slave: Option<TTYPort>,
}

impl FakeController {
    /// Starts the fake with `handler` answering every request.
    pub(crate) fn spawn(handler: impl FnMut(&Request) -> Vec<Outgoing> + Send + 'static) -> Self {
        let (mut master, slave) = TTYPort::pair().expect("pty pair");
        let path = slave.name().expect("slave pty has a name");
        master
            .set_timeout(Duration::from_millis(5))
            .expect("master timeout");
        let stop = Arc::new(AtomicBool::new(false));
        let received = Arc::new(Mutex::new(Vec::new()));
        let mut handler: Handler = Box::new(handler);
        let thread = {
            let stop = Arc::clone(&stop);
            let received = Arc::clone(&received);
            std::thread::spawn(move || {
                let mut decoder = FrameDecoder::<MAX_FRAME_LEN>::new();
                let mut buf = [0u8; 256];
                while !stop.load(Ordering::Relaxed) {
                    let n = match master.read(&mut buf) {
                        Ok(n) => n,
                        Err(e) if e.kind() == std::io::ErrorKind::TimedOut => continue,
                        Err(_) => break,
                    };
                    let requests: Vec<Request> = decoder
                        .feed::<Request>(&buf[..n])
                        .filter_map(Result::ok)
                        .collect();
                    for request in requests {
                        received.lock().expect("log").push(request);
                        for out in handler(&request) {
                            match out {
                                Outgoing::Msg(msg) => {
                                    let frame = encode(&msg).expect("encodable");
                                    if master.write_all(&frame).is_err() {
                                        return;
                                    }
                                }
                                Outgoing::Raw(bytes) => {
                                    if master.write_all(&bytes).is_err() {
                                        return;
                                    }
                                }
                                Outgoing::Sleep(d) => std::thread::sleep(d),
                            }
                        }
                    }
                }
            })
        };
        FakeController {
            path,
            stop,
            thread: Some(thread),
            received,
            slave: Some(slave),
        }
    }

    /// A fake that answers like a healthy controller at rest.
    pub(crate) fn healthy() -> Self {
        FakeController::spawn(|req| vec![Outgoing::Msg(healthy_answer(req))])
    }

    /// The pty path the host opens.
    pub(crate) fn path(&self) -> &str {
        &self.path
    }

    /// Every request received so far, in order (retransmissions included).
    pub(crate) fn received(&self) -> Vec<Request> {
        self.received.lock().expect("log").clone()
    }

    /// Stops the fake and closes both pty ends, as an unplugged cable would.
    pub(crate) fn hang_up(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        self.slave = None;
    }
}

impl Drop for FakeController {
    fn drop(&mut self) {
        self.hang_up();
    }
}

/// Reply to `req` with `result`.
pub(crate) fn reply(req: &Request, result: Result<Answer, ErrorCode>) -> ToHost {
    ToHost::Reply(Reply {
        seq: req.seq,
        result,
    })
}

/// What a healthy controller at rest answers.
pub(crate) fn healthy_answer(req: &Request) -> ToHost {
    use zfocus_protocol::Command;
    let answer = match req.body {
        Command::Hello { .. } => Answer::Hello {
            protocol_version: PROTOCOL_VERSION,
            firmware: FAKE_FIRMWARE,
        },
        Command::GetInfo => Answer::Info(sample_info()),
        Command::GetStatus => Answer::Status(sample_status(false)),
        _ => Answer::Ack,
    };
    reply(req, Ok(answer))
}

/// A rig description like the default rig's.
pub(crate) fn sample_info() -> RigInfo {
    RigInfo {
        firmware: FAKE_FIRMWARE,
        protocol_version: PROTOCOL_VERSION,
        axes: [
            Some(AxisInfo {
                axis: Axis::Piezo,
                kind: AxisKind::Piezo,
                min_nm: 0,
                max_nm: 100_000,
                resolution_pm: 95,
                max_speed_nm_per_s: 1_000_000,
                needs_homing: false,
            }),
            Some(AxisInfo {
                axis: Axis::Manipulator,
                kind: AxisKind::Stepper,
                min_nm: 0,
                max_nm: 25_000_000,
                resolution_pm: 40_000,
                max_speed_nm_per_s: 2_900_000,
                needs_homing: true,
            }),
        ],
        watchdog_timeout_us: 1_000_000,
    }
}

/// A status with the piezo at 12.345 um going to 50 um (moving or not) and the
/// manipulator parked at 12.5 mm.
pub(crate) fn sample_status(piezo_moving: bool) -> Status {
    Status {
        now_us: 2_500_000,
        axes: [
            Some(AxisStatus {
                position_nm: if piezo_moving { 12_345 } else { 50_001 },
                target_nm: 50_000,
                speed_nm_per_s: 500_000,
                moving: piezo_moving,
                homed: true,
                fault: None,
            }),
            Some(AxisStatus {
                position_nm: 12_500_000,
                target_nm: 12_500_000,
                speed_nm_per_s: 1_000_000,
                moving: false,
                homed: true,
                fault: None,
            }),
        ],
        faults: FaultSet::EMPTY,
        link: LinkStats {
            frames_ok: 7,
            ..LinkStats::default()
        },
    }
}
