//! End-to-end tests: the host's link client against the simulated rig over a real pty,
//! on the stepped clock so that every run simulates the same microseconds.
//! A test named `issueN_*` covers issue N. Tests of the host's commands and loops live in
//! `host/tests/host`, unit tests beside their code.

mod faulty_link;
mod focus_lock;
mod soft_limits;
mod stage_moves;
mod support;
mod watchdog;
