#!/usr/bin/env bash
# Runs the controller firmware image under QEMU (issue 24): the board binary built with
# `--features qemu` on QEMU's netduinoplus2 (an STM32F405, Cortex-M4F), its USART2 on a
# pseudo-terminal a host drives exactly like the NUCLEO's ST-LINK port.
#
#   bash firmware/board/qemu.sh            # builds the image, prints "port: /dev/pts/N", runs
#   bash firmware/board/qemu.sh --elf FILE # runs an image already built
#   zfocus stage --port /dev/pts/N info    # from another terminal
#
# Prints `port: PATH` on stdout once QEMU has made the pty, holds the pty open (QEMU drops
# traffic for about a second after the last client closes it, so each `zfocus` call would
# otherwise time out), and runs until SIGINT, SIGTERM or SIGHUP, then stops QEMU and exits 0.
# Refuses, exit 2, where qemu-system-arm is missing.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
elf=""
while [[ $# -gt 0 ]]; do
    case "$1" in
        --elf) elf="${2:?--elf needs a file}"; shift 2 ;;
        -h|--help) sed -n '2,13p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) echo "qemu.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
    esac
done

if ! command -v qemu-system-arm >/dev/null 2>&1; then
    echo "qemu.sh: qemu-system-arm is not installed; on Debian: apt-get install -y --no-install-recommends qemu-system-arm" >&2
    exit 2
fi

if [[ -z "$elf" ]]; then
    # Its own target folder: the NUCLEO image (size.sh) and this one keep their own ELFs.
    (cd "$here" && cargo build --release --features qemu --target-dir target/qemu >&2)
    elf="$here/target/qemu/thumbv7em-none-eabihf/release/zfocus-board-nucleo-f446"
fi
[[ -f "$elf" ]] || { echo "qemu.sh: no image at $elf" >&2; exit 2; }

log="$(mktemp)"
qemu=""
holder=""
stop() {
    [[ -n "$holder" ]] && exec {holder}>&-
    if [[ -n "$qemu" ]] && kill -0 "$qemu" 2>/dev/null; then
        kill "$qemu" 2>/dev/null || true
        wait "$qemu" 2>/dev/null || true
    fi
    rm -f "$log"
}
trap 'stop; exit 0' INT TERM HUP
trap stop EXIT

# USART1 to nowhere, USART2 (the host link) on a pty; no monitor, no display.
qemu-system-arm -M netduinoplus2 -nographic -monitor none -serial null -serial pty \
    -kernel "$elf" >"$log" 2>&1 &
qemu=$!

pty=""
for _ in $(seq 1 100); do
    pty="$(grep -o '/dev/pts/[0-9]*' "$log" | head -n 1 || true)"
    [[ -n "$pty" ]] && break
    kill -0 "$qemu" 2>/dev/null || { echo "qemu.sh: QEMU exited: $(cat "$log")" >&2; exit 1; }
    sleep 0.05
done
[[ -n "$pty" ]] || { echo "qemu.sh: QEMU printed no pty in 5 s: $(cat "$log")" >&2; exit 1; }

# Hold the pty open (never read from it) for as long as QEMU runs. QEMU's pty backend looks
# for a connected client once a second and drops what the guest sends until it has seen
# one, so the port is printed only after that second has passed.
exec {holder}<>"$pty"
sleep 1.2
echo "port: $pty"
wait "$qemu" || true
