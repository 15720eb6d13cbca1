//! [`SimRig`]: the simulated rig on its own thread, reached through real ptys.
//!
//! The thread owns the engine (controller or emulated devices, peripherals, plant, faulty
//! links) and one pty master per port of the engine: one for the zfocus controller, one
//! per device of an emulated composite rig (a PI piezo controller and a Sutter manipulator
//! on one plant). It waits in one `ppoll` on every master and on a wake-up socket, feeds
//! each port's host bytes to the engine at the present controller time, runs the engine
//! to the clock's time, and writes each port's output to its own master. The handle talks
//! to the thread through a channel and that socket. This module owns the thread and its
//! loop; the physics, the controller and the devices stay in `engine` and `emulate`.

use std::io::{Read, Write};
use std::os::fd::AsRawFd;
use std::os::unix::net::UnixStream;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{mpsc, Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration as WallDuration;

use nix::poll::{PollFd, PollFlags};
use nix::sys::time::TimeSpec;
use zfocus_firmware::{Duration, Instant};
use zfocus_protocol::Status;

use crate::boot::boot;
use crate::clock::{Clock, ClockMode};
use crate::config::SimConfig;
use crate::engine::{Engine, SimLinkStats};
use crate::error::SimError;
use crate::plant::{BusFaults, PlantTruth};
use crate::pty::Pty;

/// Events the engine runs between two looks at the pty and the control channel.
const EVENT_BUDGET: usize = 20_000;

/// In stepped mode, the pty is looked at after every this much simulated time of an
/// [`SimRig::advance`], so the host's requests are served while time runs.
const STEPPED_PTY_PERIOD: Duration = Duration::from_millis(1);

/// Real-time mode: shortest and longest wait between runs of the engine. Events are
/// simulated at their exact controller times whatever the wait; a short wait only
/// keeps unsolicited frames (events) punctual.
const REAL_TIME_MIN_WAIT: WallDuration = WallDuration::from_micros(250);
const REAL_TIME_MAX_WAIT: WallDuration = WallDuration::from_millis(20);

/// Stepped mode: longest idle wait (the pty and the control channel wake it anyway).
const STEPPED_MAX_WAIT: WallDuration = WallDuration::from_millis(100);

/// Output the host has not read yet, kept per port before the oldest bytes are dropped.
const OUTBOX_LIMIT: usize = 64 * 1024;

/// A snapshot of the rig, taken in the rig thread.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Snapshot {
    pub(crate) truth: PlantTruth,
    /// The zfocus controller's status, focus state and loop trace; none on an emulated
    /// vendor device.
    pub(crate) controller: Option<(
        Status,
        zfocus_protocol::FocusState,
        [Option<zfocus_firmware::LoopTrace>; 2],
    )>,
    /// The link's counters, summed over every port (one port: that port's).
    pub(crate) link: SimLinkStats,
}

/// What the rig thread runs: the zfocus controller's [`Engine`] or emulated vendor devices
/// ([`crate::emulate::DeviceEngine`]), each advanced event by event in controller time.
///
/// An engine has [`RigEngine::ports`] serial ports, numbered from 0, each behind its own
/// pty: the zfocus controller has one, a composite rig of vendor devices one per device.
/// A port number out of range is ignored (no bytes, no outbox).
pub(crate) trait RigEngine {
    /// How many serial ports the engine has (at least one).
    fn ports(&self) -> usize;
    /// Controller time simulated so far.
    fn now(&self) -> Instant;
    /// Bytes from the host on `port`, sent now.
    fn receive(&mut self, port: usize, bytes: &[u8]);
    /// Runs every event up to `until`; false if it stopped early after `budget` events.
    fn run_until(&mut self, until: Instant, budget: usize) -> bool;
    /// The earliest time something happens, if anything is pending.
    fn next_event(&self) -> Option<Instant>;
    /// Bytes waiting to be written to the host on `port`.
    fn outbox(&mut self, port: usize) -> Option<&mut Vec<u8>>;
    /// Whether every byte for the host, on every port, has been written.
    fn outbox_is_empty(&self) -> bool;
    /// Counts bytes the host on `port` never read.
    fn count_overflow(&mut self, port: usize, bytes: usize);
    /// The state now.
    fn snapshot(&mut self) -> Snapshot;
    /// Makes the DAC or sensor bus fail (or recover); a no-op where there is none.
    fn set_bus_faults(&mut self, faults: BusFaults);
}

/// The zfocus controller has one port, 0.
impl RigEngine for Engine {
    fn ports(&self) -> usize {
        1
    }
    fn now(&self) -> Instant {
        Engine::now(self)
    }
    fn receive(&mut self, port: usize, bytes: &[u8]) {
        if port == 0 {
            Engine::receive(self, bytes);
        }
    }
    fn run_until(&mut self, until: Instant, budget: usize) -> bool {
        Engine::run_until(self, until, budget)
    }
    fn next_event(&self) -> Option<Instant> {
        Engine::next_event(self)
    }
    fn outbox(&mut self, port: usize) -> Option<&mut Vec<u8>> {
        if port == 0 {
            Some(Engine::outbox(self))
        } else {
            None
        }
    }
    fn outbox_is_empty(&self) -> bool {
        Engine::outbox_is_empty(self)
    }
    fn count_overflow(&mut self, port: usize, bytes: usize) {
        if port == 0 {
            Engine::count_overflow(self, bytes);
        }
    }
    fn snapshot(&mut self) -> Snapshot {
        Snapshot {
            truth: self.truth(),
            controller: Some((self.status(), self.focus_state(), self.loop_traces())),
            link: self.link_stats(),
        }
    }
    fn set_bus_faults(&mut self, faults: BusFaults) {
        Engine::set_bus_faults(self, faults);
    }
}

/// Requests from the handle to the rig thread.
enum Control {
    Advance {
        by: Duration,
        done: mpsc::Sender<()>,
    },
    Snapshot {
        reply: mpsc::Sender<Snapshot>,
    },
    SetBusFaults(BusFaults),
    Shutdown,
}

/// A simulated rig: the real controller on simulated peripherals, on its own thread,
/// behind a pseudo-terminal the host opens by [`SimRig::port_path`]; or emulated vendor
/// devices on one plant, each behind its own pseudo-terminal ([`SimRig::port_paths`]).
///
/// Dropping it (or [`SimRig::shutdown`]) stops the thread and closes the ptys.
#[derive(Debug)]
pub struct SimRig {
    /// One pty slave path per port, in port order; never empty.
    paths: Vec<String>,
    /// The rig's clock, also handed out by [`SimRig::clock`].
    time: RigClock,
    thread: Option<JoinHandle<()>>,
    /// Last snapshot seen, answered when the thread is gone.
    last: Mutex<Option<Snapshot>>,
}

/// A handle on a rig's clock that borrows nothing from the [`SimRig`], so that a stage
/// driver can own it ([`SimRig::clock`]): it reads controller time and lets time pass
/// exactly as [`SimRig::now`] and [`SimRig::try_advance`] do. Once the rig thread has
/// stopped, [`RigClock::try_advance`] errs with [`SimError::RigStopped`].
#[derive(Debug, Clone)]
pub struct RigClock {
    mode: ClockMode,
    control: mpsc::Sender<Control>,
    wake: Arc<UnixStream>,
    /// Controller time the thread has simulated up to (stepped clock).
    now_us: Arc<AtomicU64>,
    /// The thread's clock, read directly on the real-time clock.
    clock: Clock,
    /// Cleared when the rig thread ends.
    running: Arc<AtomicBool>,
}

/// Clears the rig's `running` flag when the rig thread ends, however it ends.
struct Running(Arc<AtomicBool>);

impl Drop for Running {
    fn drop(&mut self) {
        self.0.store(false, Ordering::Release);
    }
}

impl RigClock {
    /// The clock the rig runs on.
    pub fn mode(&self) -> ClockMode {
        self.mode
    }

    /// Controller time: on the stepped clock, the time simulated up to; on the real-time
    /// clock, the time at which a request sent now is handled.
    pub fn now(&self) -> Instant {
        match self.clock {
            Clock::RealTime { .. } => self.clock.now(),
            Clock::Stepped { .. } => Instant::from_micros(self.now_us.load(Ordering::Acquire)),
        }
    }

    /// Lets `d` of controller time pass, blocking until it has (see [`SimRig::advance`]).
    pub fn try_advance(&self, d: Duration) -> Result<(), SimError> {
        if self.mode == ClockMode::RealTime {
            std::thread::sleep(WallDuration::from_micros(d.as_micros()));
            return self.alive();
        }
        let (done, wait) = mpsc::channel();
        self.send(Control::Advance { by: d, done })?;
        wait.recv().map_err(|_| SimError::RigStopped)
    }

    /// The plant's true state now, from any thread (e.g. a camera's): the same reading
    /// as [`SimRig::try_truth`].
    pub fn truth(&self) -> Result<PlantTruth, SimError> {
        let (reply, wait) = mpsc::channel();
        self.send(Control::Snapshot { reply })?;
        wait.recv()
            .map(|s| s.truth)
            .map_err(|_| SimError::RigStopped)
    }

    fn send(&self, msg: Control) -> Result<(), SimError> {
        self.control.send(msg).map_err(|_| SimError::RigStopped)?;
        // A full socket already holds a wake-up: the error can be ignored.
        let _ = (&*self.wake).write(&[1]);
        Ok(())
    }

    fn alive(&self) -> Result<(), SimError> {
        if self.running.load(Ordering::Acquire) {
            Ok(())
        } else {
            Err(SimError::RigStopped)
        }
    }
}

impl SimRig {
    /// Validates `config`, starts the rig thread, boots the rig (in simulated time) and
    /// creates the pty; returns once the port is ready for a host.
    pub fn spawn(config: SimConfig) -> Result<SimRig, SimError> {
        config.validate()?;
        let mode = config.clock;
        let busy_poll = config.busy_poll;
        Self::start(mode, busy_poll, move || {
            let mut engine = Engine::new(&config);
            boot(&mut engine, &config)?;
            Ok(engine)
        })
    }

    /// Starts the rig thread on the engine `make` builds there, and creates one pty per
    /// port of that engine (at least one).
    pub(crate) fn start<E: RigEngine>(
        mode: ClockMode,
        busy_poll: WallDuration,
        make: impl FnOnce() -> Result<E, SimError> + Send + 'static,
    ) -> Result<SimRig, SimError> {
        let (wake, wake_rx) = UnixStream::pair().map_err(|source| SimError::Io {
            doing: "creating the rig's wake-up socket",
            source,
        })?;
        for s in [&wake, &wake_rx] {
            s.set_nonblocking(true).map_err(|source| SimError::Io {
                doing: "making the wake-up socket non-blocking",
                source,
            })?;
        }
        let (control, control_rx) = mpsc::channel();
        let (ready_tx, ready_rx) = mpsc::channel();
        let now_us = Arc::new(AtomicU64::new(0));
        let thread_now = now_us.clone();
        let running = Arc::new(AtomicBool::new(true));
        let thread_running = Running(running.clone());
        let thread = std::thread::Builder::new()
            .name("zfocus-sim-rig".into())
            .spawn(move || {
                let _running = thread_running;
                // The ptys are made after the engine, which knows how many ports it has.
                let made = make().and_then(|engine| {
                    let ptys = (0..engine.ports().max(1))
                        .map(|_| Pty::open())
                        .collect::<Result<Vec<_>, _>>()?;
                    Ok((engine, ptys))
                });
                let (engine, ptys) = match made {
                    Ok(made) => made,
                    Err(e) => {
                        let _ = ready_tx.send(Err(e));
                        return;
                    }
                };
                thread_now.store(engine.now().as_micros(), Ordering::Release);
                let clock = Clock::new(mode, engine.now());
                let paths = ptys.iter().map(|p| p.path().to_owned()).collect();
                let _ = ready_tx.send(Ok((clock, paths)));
                RigLoop {
                    engine,
                    clock,
                    ptys,
                    wake: wake_rx,
                    control: control_rx,
                    now_us: thread_now,
                    read_buf: [0; 512],
                    busy_poll,
                }
                .run();
            })
            .map_err(|source| SimError::Io {
                doing: "starting the rig thread",
                source,
            })?;
        match ready_rx.recv() {
            Ok(Ok((clock, paths))) => {
                let rig = SimRig {
                    paths,
                    time: RigClock {
                        mode,
                        control,
                        wake: Arc::new(wake),
                        now_us,
                        clock,
                        running,
                    },
                    thread: Some(thread),
                    last: Mutex::new(None),
                };
                // So that `truth()` always has a last known state to fall back on.
                rig.snapshot()?;
                Ok(rig)
            }
            Ok(Err(e)) => {
                let _ = thread.join();
                Err(e)
            }
            Err(_) => {
                let _ = thread.join();
                Err(SimError::RigStopped)
            }
        }
    }

    /// Path of the serial port to open, e.g. `/dev/pts/3`: the zfocus controller's, or the
    /// first emulated device's (see [`SimRig::port_paths`]).
    pub fn port_path(&self) -> &str {
        self.paths.first().map_or("", String::as_str)
    }

    /// Path of every serial port, in port order: the zfocus controller's one, or one per
    /// emulated device in the order the devices were given ([`SimRig::emulate_kinds`]).
    pub fn port_paths(&self) -> &[String] {
        &self.paths
    }

    /// The clock the rig runs on.
    pub fn clock_mode(&self) -> ClockMode {
        self.time.mode
    }

    /// A handle on the rig's clock that can be kept apart from the rig (a stage driver
    /// that waits in the rig's time owns one).
    pub fn clock(&self) -> RigClock {
        self.time.clone()
    }

    /// Controller time: on the stepped clock, the time simulated up to; on the real-time
    /// clock, the time at which a request sent now is handled.
    pub fn now(&self) -> Instant {
        self.time.now()
    }

    /// Lets `d` of controller time pass, blocking until it has.
    ///
    /// Stepped clock: runs the rig for `d` of simulated time (much faster than real time),
    /// serving requests that arrive meanwhile at the simulated time they are read.
    /// For a deterministic run, wait for each request's reply before advancing.
    /// Real-time clock: sleeps for `d`. If the rig thread has stopped, returns at once
    /// (see [`SimRig::try_advance`]).
    pub fn advance(&self, d: Duration) {
        let _ = self.try_advance(d);
    }

    /// [`SimRig::advance`], reporting a stopped rig thread.
    pub fn try_advance(&self, d: Duration) -> Result<(), SimError> {
        self.time.try_advance(d)
    }

    /// The plant's true state now (the last one seen if the rig thread has stopped).
    pub fn truth(&self) -> PlantTruth {
        match self.snapshot() {
            Ok(s) => s.truth,
            // `spawn` took a snapshot, so there is one unless the lock was poisoned.
            Err(_) => self.last_snapshot().map(|s| s.truth).unwrap_or_else(|| {
                crate::plant::Plant::new(&crate::plant::PlantConfig::default_rig()).truth()
            }),
        }
    }

    /// [`SimRig::truth`], reporting a stopped rig thread.
    pub fn try_truth(&self) -> Result<PlantTruth, SimError> {
        self.snapshot().map(|s| s.truth)
    }

    /// What the controller would answer to `GetStatus` now (read directly, not over the link).
    /// An emulated vendor device has no zfocus controller: [`SimError::NoController`].
    pub fn controller_status(&self) -> Result<Status, SimError> {
        self.snapshot()?
            .controller
            .map(|c| c.0)
            .ok_or(SimError::NoController)
    }

    /// What the controller would answer to `GetFocusState` now (its filter and lock,
    /// read directly, not over the link: a referee beside a host that holds the port).
    pub fn focus_state(&self) -> Result<zfocus_protocol::FocusState, SimError> {
        self.snapshot()?
            .controller
            .map(|c| c.1)
            .ok_or(SimError::NoController)
    }

    /// The controller's share of the last two measured frames' way to the piezo, the
    /// older first (decode, filter, lock and DAC-write times on this machine's wall
    /// clock in ns, and the controller time of the DAC write), read directly
    /// ([`zfocus_firmware::Controller::loop_traces`]).
    pub fn loop_traces(&self) -> Result<[Option<zfocus_firmware::LoopTrace>; 2], SimError> {
        self.snapshot()?
            .controller
            .map(|c| c.2)
            .ok_or(SimError::NoController)
    }

    /// Counters of the simulated link; on a rig of several emulated devices, summed over
    /// their links (bytes, drops, frames of every port together).
    pub fn link_stats(&self) -> Result<SimLinkStats, SimError> {
        self.snapshot().map(|s| s.link)
    }

    /// Makes the DAC's SPI bus or the position sensor fail (or recover), as a broken cable would.
    pub fn set_bus_faults(&self, faults: BusFaults) -> Result<(), SimError> {
        self.send(Control::SetBusFaults(faults))
    }

    /// Stops the rig thread and closes the ptys (also done on drop).
    pub fn shutdown(mut self) {
        self.stop();
    }

    fn snapshot(&self) -> Result<Snapshot, SimError> {
        let (reply, wait) = mpsc::channel();
        self.send(Control::Snapshot { reply })?;
        let snap = wait.recv().map_err(|_| SimError::RigStopped)?;
        if let Ok(mut last) = self.last.lock() {
            *last = Some(snap);
        }
        Ok(snap)
    }

    fn last_snapshot(&self) -> Option<Snapshot> {
        self.last.lock().ok().and_then(|l| *l)
    }

    fn send(&self, msg: Control) -> Result<(), SimError> {
        self.time.send(msg)
    }

    fn stop(&mut self) {
        if let Some(thread) = self.thread.take() {
            let _ = self.send(Control::Shutdown);
            let _ = thread.join();
        }
    }
}

impl Drop for SimRig {
    fn drop(&mut self) {
        self.stop();
    }
}

/// The rig thread's state.
struct RigLoop<E> {
    engine: E,
    clock: Clock,
    /// One pty per port, port `i` at index `i`.
    ptys: Vec<Pty>,
    wake: UnixStream,
    control: mpsc::Receiver<Control>,
    now_us: Arc<AtomicU64>,
    read_buf: [u8; 512],
    /// [`SimConfig::busy_poll`].
    busy_poll: WallDuration,
}

impl<E: RigEngine> RigLoop<E> {
    fn run(mut self) {
        loop {
            // Control first: an advance or a snapshot sees every byte read so far.
            loop {
                match self.control.try_recv() {
                    Ok(Control::Advance { by, done }) => {
                        self.advance(by);
                        let _ = done.send(());
                    }
                    Ok(Control::Snapshot { reply }) => {
                        self.catch_up();
                        let _ = reply.send(self.engine.snapshot());
                    }
                    Ok(Control::SetBusFaults(faults)) => {
                        self.catch_up();
                        self.engine.set_bus_faults(faults);
                    }
                    Ok(Control::Shutdown) | Err(mpsc::TryRecvError::Disconnected) => return,
                    Err(mpsc::TryRecvError::Empty) => break,
                }
            }
            self.catch_up();
            self.serve_pty();
            self.publish_now();
            let wait = self.wait_time();
            self.wait(wait);
        }
    }

    /// Runs the engine to the clock's time (real time) or just the events due now (stepped).
    fn catch_up(&mut self) {
        let target = self.clock.now();
        self.engine.run_until(target, EVENT_BUDGET);
    }

    /// Reads what the hosts sent on every port, in port order (handled at the present
    /// controller time), and writes what each port sent back.
    fn serve_pty(&mut self) {
        for (port, pty) in self.ptys.iter_mut().enumerate() {
            loop {
                match pty.read_available(&mut self.read_buf) {
                    Ok(0) | Err(_) => break,
                    Ok(n) => {
                        let bytes = self.read_buf.get(..n).unwrap_or(&[]);
                        self.engine.receive(port, bytes);
                    }
                }
            }
        }
        self.flush();
    }

    fn flush(&mut self) {
        for (port, pty) in self.ptys.iter_mut().enumerate() {
            let Some(outbox) = self.engine.outbox(port) else {
                continue;
            };
            if outbox.is_empty() {
                continue;
            }
            let written = pty.write_some(outbox).unwrap_or(0).min(outbox.len());
            outbox.drain(..written);
            let excess = outbox.len().saturating_sub(OUTBOX_LIMIT);
            if excess > 0 {
                outbox.drain(..excess);
                self.engine.count_overflow(port, excess);
            }
        }
    }

    /// Stepped clock: run `by` of simulated time, looking at the pty every millisecond.
    fn advance(&mut self, by: Duration) {
        let end = self.clock.advance(by);
        if !self.clock.is_stepped() {
            return;
        }
        self.serve_pty();
        while self.engine.now() < end {
            let chunk_end = (self.engine.now() + STEPPED_PTY_PERIOD).min(end);
            while !self.engine.run_until(chunk_end, EVENT_BUDGET) {}
            self.serve_pty();
            self.publish_now();
        }
    }

    fn publish_now(&self) {
        self.now_us
            .store(self.engine.now().as_micros(), Ordering::Release);
    }

    /// How long to wait for the host before running the engine again.
    fn wait_time(&self) -> WallDuration {
        if self.clock.is_stepped() {
            // Only the host or the handle can make anything happen.
            return if self.engine.outbox_is_empty() {
                STEPPED_MAX_WAIT
            } else {
                REAL_TIME_MAX_WAIT
            };
        }
        match self.engine.next_event() {
            None => REAL_TIME_MAX_WAIT,
            Some(at) => {
                let now = self.clock.now();
                if at <= now {
                    WallDuration::ZERO
                } else {
                    WallDuration::from_micros((at - now).as_micros())
                        .clamp(REAL_TIME_MIN_WAIT, REAL_TIME_MAX_WAIT)
                }
            }
        }
    }

    /// Waits until a host sends on any port, the handle calls, or `timeout` passes.
    fn wait(&mut self, timeout: WallDuration) {
        if timeout.is_zero() {
            return;
        }
        // Every master, then the wake-up socket.
        let mut fds: Vec<PollFd> = self
            .ptys
            .iter()
            .map(|p| PollFd::new(p.master_fd(), PollFlags::POLLIN))
            .chain([PollFd::new(self.wake.as_raw_fd(), PollFlags::POLLIN)])
            .collect();
        let ready = spin_then_poll(&mut fds, self.busy_poll.min(timeout), timeout);
        let hangup = PollFlags::POLLHUP | PollFlags::POLLERR | PollFlags::POLLNVAL;
        let hung_up = fds
            .iter()
            .take(self.ptys.len())
            .any(|fd| fd.revents().is_some_and(|r| r.intersects(hangup)));
        if ready.is_ok() && hung_up {
            // Cannot happen while the slave is held open; never spin if it does.
            std::thread::sleep(timeout);
        }
        let mut sink = [0u8; 64];
        while matches!((&self.wake).read(&mut sink), Ok(n) if n > 0) {}
    }
}

/// `ppoll` on `fds`: first without sleeping, again and again for up to `spin`, then
/// sleeping for what is left of `timeout`.
fn spin_then_poll(
    fds: &mut [PollFd],
    spin: WallDuration,
    timeout: WallDuration,
) -> nix::Result<nix::libc::c_int> {
    let start = std::time::Instant::now();
    if !spin.is_zero() {
        loop {
            match nix::poll::ppoll(fds, Some(TimeSpec::from(WallDuration::ZERO)), None) {
                Ok(0) => {}
                other => return other,
            }
            if start.elapsed() >= spin {
                break;
            }
            std::hint::spin_loop();
        }
    }
    let left = timeout.saturating_sub(start.elapsed());
    nix::poll::ppoll(fds, Some(TimeSpec::from(left)), None)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::BootState;

    fn assert_send_sync<T: Send + Sync>() {}

    #[test]
    fn the_handle_can_be_shared_between_threads() {
        assert_send_sync::<SimRig>();
    }

    #[test]
    fn a_spinning_wait_sees_a_byte_at_once_and_keeps_its_timeout_without_one() {
        let (mut tx, rx) = UnixStream::pair().unwrap();
        let fd = || [PollFd::new(rx.as_raw_fd(), PollFlags::POLLIN)];
        for (spin, timeout) in [(10, 30), (50, 30), (0, 30)] {
            let (spin, timeout) = (
                WallDuration::from_millis(spin),
                WallDuration::from_millis(timeout),
            );
            let started = std::time::Instant::now();
            let mut fds = fd();
            assert_eq!(spin_then_poll(&mut fds, spin.min(timeout), timeout), Ok(0));
            let waited = started.elapsed();
            assert!(
                waited >= timeout && waited < timeout * 20,
                "spin {spin:?}, timeout {timeout:?}: {waited:?}"
            );
        }
        tx.write_all(&[1]).unwrap();
        for spin in [0, 10] {
            let mut fds = fd();
            let started = std::time::Instant::now();
            let spin = WallDuration::from_millis(spin);
            let ready = spin_then_poll(&mut fds, spin, WallDuration::from_secs(5));
            assert_eq!(ready, Ok(1));
            assert!(fds[0].revents().unwrap().contains(PollFlags::POLLIN));
            assert!(started.elapsed() < WallDuration::from_secs(1));
        }
    }

    #[test]
    fn spawn_refuses_a_bad_config_before_starting_anything() {
        let mut config = SimConfig::stepped();
        config.plant.sensor_noise_nm_rms = f64::NAN;
        assert!(matches!(
            SimRig::spawn(config),
            Err(SimError::InvalidPlant {
                field: "sensor_noise_nm_rms",
                ..
            })
        ));
    }

    #[test]
    fn stepped_time_moves_only_in_advance_and_shutdown_stops_the_thread() {
        let rig = SimRig::spawn(SimConfig {
            boot: BootState::Fresh,
            ..SimConfig::stepped()
        })
        .unwrap();
        assert_eq!(rig.clock_mode(), ClockMode::Stepped);
        std::thread::sleep(WallDuration::from_millis(5));
        assert_eq!(rig.now().as_micros(), 0);
        rig.advance(Duration::from_micros(12_345));
        assert_eq!(rig.now().as_micros(), 12_345);
        assert_eq!(rig.truth().now.as_micros(), 12_345);
        assert_eq!(rig.controller_status().unwrap().now_us, 12_345);
        rig.shutdown();
    }
}
