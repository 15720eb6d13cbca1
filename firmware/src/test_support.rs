//! Test doubles for the controller's tests (the unit tests, and with the `test-support`
//! feature the closed-loop tests in `tests/`): a bench of simulated hardware behind the
//! real traits, a [`Rig`] that runs the controller on it on a clock of its own, and the
//! one seeded Gaussian sequence the filter and lock tests draw from ([`Gauss`]).
//! Not part of the firmware's API: test code, where a panic is a test failure.
//!
//! One [`Bench`] (shared through `Rc<RefCell<_>>`) holds the DAC codes written,
//! an ideal sensor that reads the DAC's position back, and a stepper plant
//! whose pins move a physical step counter and whose limit switches close at
//! set positions. Fault switches make the buses fail on demand.

use std::cell::RefCell;
use std::rc::Rc;
use std::vec::Vec;

use embedded_hal::digital::{ErrorType as PinErrorType, InputPin, OutputPin};
use embedded_hal::spi::{ErrorKind, ErrorType as SpiErrorType, Operation, SpiDevice};
use zfocus_protocol::{FrameDecoder, ToHost};

use crate::dac::{DAC_BITS, DAC_MAX_CODE};
use crate::piezo::PiezoHw;
use crate::sensor::PositionSensor;
use crate::stepper::StepperHw;
use crate::{Controller, ControllerConfig, Instant};
use zfocus_protocol::{
    encode, Answer, Axis, AxisStatus, Command, ErrorCode, Event, Reply, Request,
};

/// The simulated hardware.
#[derive(Debug, Default)]
pub struct Bench {
    /// Every DAC code written, in order.
    pub codes: Vec<u32>,
    /// Make SPI transactions fail.
    pub spi_fail: bool,
    /// Make sensor reads fail.
    pub sensor_fail: bool,
    /// Added to the ideal readback, nm.
    pub sensor_offset_nm: i32,
    /// Piezo range for the ideal readback, nm.
    pub range_nm: i32,
    /// Physical stepper position, steps.
    pub pos_steps: i64,
    /// Steps pulsed.
    pub steps: u64,
    /// `(time, dir_high)` of every step.
    pub step_log: Vec<(u64, bool)>,
    /// Test clock, us, stamped on steps.
    pub now_us: u64,
    pub dir_high: bool,
    pub step_high: bool,
    pub enable_high: bool,
    /// Low switch closed at `pos_steps <= low_switch`.
    pub low_switch: i64,
    /// High switch closed at `pos_steps >= high_switch`.
    pub high_switch: i64,
    /// DIR changes while STEP was high (must never happen).
    pub dir_glitches: u32,
    /// Lowest and highest physical position ever reached, steps.
    pub pos_min: i64,
    pub pos_max: i64,
}

pub type Shared = Rc<RefCell<Bench>>;

/// A bench with the default rig's piezo range and switches beyond 25 mm of travel.
pub fn bench() -> Shared {
    Rc::new(RefCell::new(Bench {
        range_nm: 100_000,
        low_switch: -1,
        high_switch: 625_001,
        ..Bench::default()
    }))
}

pub struct TestSpi(pub Shared);
pub struct TestSensor(pub Shared);
pub struct StepPin(pub Shared);
pub struct DirPin(pub Shared);
pub struct EnPin(pub Shared);
pub struct LowPin(pub Shared);
pub struct HighPin(pub Shared);

pub fn piezo_hw(b: &Shared) -> PiezoHw<TestSpi, TestSensor> {
    PiezoHw {
        spi: TestSpi(b.clone()),
        sensor: TestSensor(b.clone()),
    }
}

pub fn stepper_hw(b: &Shared) -> StepperHw<StepPin, DirPin, EnPin, LowPin, HighPin> {
    StepperHw {
        step: StepPin(b.clone()),
        dir: DirPin(b.clone()),
        enable: EnPin(b.clone()),
        limit_low: LowPin(b.clone()),
        limit_high: HighPin(b.clone()),
    }
}

impl SpiErrorType for TestSpi {
    type Error = ErrorKind;
}

impl SpiDevice for TestSpi {
    fn transaction(&mut self, operations: &mut [Operation<'_, u8>]) -> Result<(), ErrorKind> {
        let mut b = self.0.borrow_mut();
        if b.spi_fail {
            return Err(ErrorKind::Other);
        }
        for op in operations.iter() {
            if let Operation::Write(bytes) = op {
                assert_eq!(bytes.len(), 3, "the DAC takes 24-bit words");
                let word = u32::from_be_bytes([0, bytes[0], bytes[1], bytes[2]]);
                assert_eq!(word >> DAC_BITS, 0b0001, "DAC register address");
                b.codes.push(word & DAC_MAX_CODE);
            }
        }
        Ok(())
    }
}

impl PositionSensor for TestSensor {
    type Error = ();

    fn read_position_nm(&mut self) -> Result<i32, ()> {
        let b = self.0.borrow();
        if b.sensor_fail {
            return Err(());
        }
        let code = i64::from(b.codes.last().copied().unwrap_or(0));
        let range = i64::from(b.range_nm);
        let nm = (code * range * 2 + i64::from(DAC_MAX_CODE)) / (2 * i64::from(DAC_MAX_CODE));
        Ok(nm as i32 + b.sensor_offset_nm)
    }
}

macro_rules! infallible_pin {
    ($($t:ty),*) => {$(
        impl PinErrorType for $t {
            type Error = core::convert::Infallible;
        }
    )*};
}
infallible_pin!(StepPin, DirPin, EnPin, LowPin, HighPin);

impl OutputPin for StepPin {
    fn set_low(&mut self) -> Result<(), Self::Error> {
        self.0.borrow_mut().step_high = false;
        Ok(())
    }

    fn set_high(&mut self) -> Result<(), Self::Error> {
        let mut b = self.0.borrow_mut();
        if !b.step_high {
            let d = if b.dir_high { 1 } else { -1 };
            b.pos_steps += d;
            b.pos_min = b.pos_min.min(b.pos_steps);
            b.pos_max = b.pos_max.max(b.pos_steps);
            b.steps += 1;
            let entry = (b.now_us, b.dir_high);
            b.step_log.push(entry);
        }
        b.step_high = true;
        Ok(())
    }
}

impl OutputPin for DirPin {
    fn set_low(&mut self) -> Result<(), Self::Error> {
        let mut b = self.0.borrow_mut();
        if b.step_high {
            b.dir_glitches += 1;
        }
        b.dir_high = false;
        Ok(())
    }

    fn set_high(&mut self) -> Result<(), Self::Error> {
        let mut b = self.0.borrow_mut();
        if b.step_high {
            b.dir_glitches += 1;
        }
        b.dir_high = true;
        Ok(())
    }
}

impl OutputPin for EnPin {
    fn set_low(&mut self) -> Result<(), Self::Error> {
        self.0.borrow_mut().enable_high = false;
        Ok(())
    }

    fn set_high(&mut self) -> Result<(), Self::Error> {
        self.0.borrow_mut().enable_high = true;
        Ok(())
    }
}

impl InputPin for LowPin {
    fn is_high(&mut self) -> Result<bool, Self::Error> {
        let b = self.0.borrow();
        Ok(b.pos_steps <= b.low_switch)
    }

    fn is_low(&mut self) -> Result<bool, Self::Error> {
        self.is_high().map(|h| !h)
    }
}

impl InputPin for HighPin {
    fn is_high(&mut self) -> Result<bool, Self::Error> {
        let b = self.0.borrow();
        Ok(b.pos_steps >= b.high_switch)
    }

    fn is_low(&mut self) -> Result<bool, Self::Error> {
        self.is_high().map(|h| !h)
    }
}

/// Decodes every frame in `bytes` as a [`ToHost`]; panics on a bad one (tests only).
pub fn decode_all(bytes: &[u8]) -> Vec<ToHost> {
    let mut d = FrameDecoder::<128>::new();
    d.feed::<ToHost>(bytes)
        .map(|r| r.expect("controller frames decode"))
        .collect()
}

/// Minimal COBS encoder (test only) for hand-made frames.
pub fn cobs_encode(data: &[u8]) -> Vec<u8> {
    let mut out = vec![0u8];
    let mut code_idx = 0;
    let mut code = 1u8;
    for &byte in data {
        if byte == 0 {
            out[code_idx] = code;
            code_idx = out.len();
            out.push(0);
            code = 1;
        } else {
            out.push(byte);
            code += 1;
            if code == 0xFF {
                out[code_idx] = code;
                code_idx = out.len();
                out.push(0);
                code = 1;
            }
        }
    }
    out[code_idx] = code;
    out.push(0);
    out
}

/// A deterministic N(0, 1) sequence (xorshift64 + Box-Muller), so the tests need no RNG
/// crate and give the same numbers every run.
pub struct Gauss(pub u64);

impl Gauss {
    /// Uniform in (0, 1).
    pub fn uniform(&mut self) -> f64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        ((self.0 >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }

    /// The next N(0, 1) sample.
    #[allow(clippy::should_implement_trait)] // a draw, not an iterator; test code
    pub fn next(&mut self) -> f64 {
        let (u1, u2) = (self.uniform(), self.uniform());
        (-2.0 * u1.ln()).sqrt() * (2.0 * core::f64::consts::PI * u2).cos()
    }
}

/// The controller on the bench's hardware.
pub type TestController = Controller<TestSpi, TestSensor, StepPin, DirPin, EnPin, LowPin, HighPin>;

/// A controller on the bench, a clock, and everything it sent.
pub struct Rig {
    pub c: TestController,
    pub b: Shared,
    pub now_us: u64,
    /// Every message sent, with the time it was taken from the queue.
    pub log: Vec<(u64, ToHost)>,
}

impl Rig {
    pub fn new(config: ControllerConfig) -> Self {
        let b = bench();
        let c = Controller::new(
            config,
            piezo_hw(&b),
            Some(stepper_hw(&b)),
            Instant::from_micros(0),
        );
        Rig {
            c,
            b,
            now_us: 0,
            log: Vec::new(),
        }
    }

    pub fn homed() -> Self {
        let mut cfg = ControllerConfig::default_rig();
        cfg.stepper.needs_homing = false;
        Rig::new(cfg)
    }

    pub fn now(&self) -> Instant {
        Instant::from_micros(self.now_us)
    }

    /// Takes every queued frame; returns them and logs them.
    pub fn drain(&mut self) -> Vec<ToHost> {
        let mut out = Vec::new();
        while let Some(frame) = self.c.pop_outbound() {
            let msgs = decode_all(&frame);
            assert_eq!(msgs.len(), 1, "one message per frame");
            out.extend(msgs);
        }
        for m in &out {
            self.log.push((self.now_us, *m));
        }
        out
    }

    /// Feeds raw bytes now; returns what was sent back.
    pub fn feed(&mut self, bytes: &[u8]) -> Vec<ToHost> {
        self.c.handle_bytes(bytes, self.now());
        self.drain()
    }

    /// Sends one request now; returns its reply's result (exactly one reply, same seq).
    pub fn send(&mut self, seq: u16, body: Command) -> Result<Answer, ErrorCode> {
        let frame = encode(&Request { seq, body }).unwrap();
        let out = self.feed(&frame);
        let replies: Vec<Reply> = out
            .iter()
            .filter_map(|m| match m {
                ToHost::Reply(r) => Some(*r),
                ToHost::Event(_) => None,
            })
            .collect();
        assert_eq!(replies.len(), 1, "exactly one reply: {out:?}");
        assert_eq!(replies[0].seq, seq);
        replies[0].result
    }

    /// Polls at every deadline up to `end_us`, stamping the bench clock.
    pub fn run_to(&mut self, end_us: u64) {
        for _ in 0..10_000_000 {
            match self.c.poll_at() {
                Some(t) if t.as_micros() <= end_us => {
                    self.now_us = t.as_micros().max(self.now_us);
                    self.b.borrow_mut().now_us = self.now_us;
                    self.c.poll(self.now());
                    self.drain();
                }
                _ => {
                    self.now_us = end_us.max(self.now_us);
                    self.c.poll(self.now());
                    self.drain();
                    return;
                }
            }
        }
        panic!("poll_at did not advance");
    }

    pub fn events(&self) -> Vec<Event> {
        self.log
            .iter()
            .filter_map(|(_, m)| match m {
                ToHost::Event(e) => Some(*e),
                ToHost::Reply(_) => None,
            })
            .collect()
    }

    pub fn steps(&self) -> u64 {
        self.b.borrow().steps
    }

    pub fn dac_writes(&self) -> usize {
        self.b.borrow().codes.len()
    }

    pub fn axis(&self, axis: Axis) -> AxisStatus {
        self.c.status(self.now()).axes[axis.index()].unwrap()
    }
}

/// A `MoveTo` request.
pub fn move_to(axis: Axis, position_nm: i32) -> Command {
    Command::MoveTo { axis, position_nm }
}
