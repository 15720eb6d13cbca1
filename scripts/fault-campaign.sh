#!/usr/bin/env bash
# Issue 17's fault campaign in numbers (not a test: real time on the simulated rig,
# bounded to a few minutes): relative moves over a lossy link with the controller's
# own state as the truth, Ctrl-C/SIGTERM on waiting manipulator moves (timed on the
# controller's clock), waits that give up on a slow link, and every file command on
# hostile inputs (exit code, hang, peak memory). Prints markdown tables.
#
#   scripts/fault-campaign.sh [--moves N] [--neighbour-moves N] [--interrupts N] [--give-ups N]
#
# PROFILE=release (the default) or PROFILE=dev picks the build; the counts default to
# the issue's targets (1000 moves on the README's lossy link, 200 on a harsher
# neighbour, 50 interrupts, 10 give-ups).
set -euo pipefail
cd "$(dirname "$0")/.."
PROFILE=${PROFILE:-release}
cargo build --profile "$PROFILE" -p zfocus --bin zfocus -p zfocus-tests --bin fault-campaign
DIR=target/$([[ "$PROFILE" == dev ]] && echo debug || echo "$PROFILE")
exec "$DIR/fault-campaign" --zfocus "$DIR/zfocus" "$@"
