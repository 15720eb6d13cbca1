//! End-to-end tests of zfocus live in `tests/e2e/`: the real host link and the
//! simulated rig (the real controller code on simulated peripherals) over a pty.
//! This library is empty; it exists so the package has a target to document.
