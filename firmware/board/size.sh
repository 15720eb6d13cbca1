#!/usr/bin/env bash
# Builds the NUCLEO-F446RE firmware (release) and its QEMU variant (`--features qemu`, issue
# 24), and prints the flash and RAM use of each in bytes.
#
#   flash = text + data   (code, read-only data and the vector table, plus .data's load image)
#   ram   = data + bss    (static RAM; the stack grows down from the top of RAM into the rest)
#
# Exits non-zero if a build fails, no size tool can read an ELF, or an image has no code (an
# ELF linked without cortex-m-rt's linker script has an empty .text: it would flash nothing).
# Size tool, first found: llvm-size from rustup's llvm-tools component, llvm-size or
# arm-none-eabi-size on PATH, else the ELF section headers parsed with python3
# (ZFOCUS_SIZE_TOOL=python3 forces that last one).
set -euo pipefail

cd "$(dirname "${BASH_SOURCE[0]}")"   # .cargo/config.toml (target, linker script) is read from here

readonly TARGET=thumbv7em-none-eabihf
readonly FLASH_BYTES=$((512 * 1024))
readonly RAM_BYTES=$((128 * 1024))

if command -v rustup >/dev/null 2>&1 && ! rustup target list --installed | grep -qx "$TARGET"; then
    rustup target add "$TARGET"
fi

# The ELF of a build: `cargo build --release` with `$2...` into the target folder `$1`.
build() {
    local dir="$1"
    shift
    cargo build --release --target-dir "$dir" "$@" >&2
    local elf="$dir/$TARGET/release/zfocus-board-nucleo-f446"
    [[ -f "$elf" ]] || { echo "size.sh: no ELF at $elf after the build" >&2; exit 1; }
    echo "$elf"
}

# Prints "text data bss" (Berkeley convention: text = allocated read-only sections,
# data = allocated writable PROGBITS, bss = allocated NOBITS).
berkeley() {
    local elf="$1" tool host
    host="$(rustc -vV | sed -n 's/^host: //p')"
    tool="$(rustc --print sysroot)/lib/rustlib/$host/bin/llvm-size"
    if [[ ! -x "$tool" ]] && command -v rustup >/dev/null 2>&1; then
        rustup component add llvm-tools >/dev/null 2>&1 || true
    fi
    if [[ "${ZFOCUS_SIZE_TOOL:-}" == python3 ]]; then tool=""
    elif [[ -x "$tool" ]]; then :
    elif command -v llvm-size >/dev/null 2>&1; then tool=llvm-size
    elif command -v arm-none-eabi-size >/dev/null 2>&1; then tool=arm-none-eabi-size
    else tool=""
    fi
    if [[ -n "$tool" ]]; then
        echo "size tool: $tool" >&2
        "$tool" -B "$elf" | awk 'NR == 2 { print $1, $2, $3 }'
        return
    fi
    echo "size tool: python3 ELF section headers" >&2
    python3 - "$elf" <<'PY'
import struct, sys
with open(sys.argv[1], "rb") as f:
    elf = f.read()
if elf[:4] != b"\x7fELF" or elf[4] != 1 or elf[5] != 1:
    sys.exit("size.sh: not a 32-bit little-endian ELF")
shoff, = struct.unpack_from("<I", elf, 0x20)
shentsize, shnum = struct.unpack_from("<HH", elf, 0x2E)
SHF_WRITE, SHF_ALLOC, SHT_NOBITS = 0x1, 0x2, 8
text = data = bss = 0
for i in range(shnum):
    _name, sh_type, flags, _addr, _off, size = struct.unpack_from("<IIIIII", elf, shoff + i * shentsize)
    if not flags & SHF_ALLOC:
        continue
    if sh_type == SHT_NOBITS:
        bss += size
    elif flags & SHF_WRITE:
        data += size
    else:
        text += size
print(text, data, bss)
PY
}

# Less than this much code is no firmware (the vector table alone is 0x1c8 bytes).
readonly MIN_TEXT_BYTES=4096

report() {
    local name="$1" elf="$2" text data bss
    read -r text data bss < <(berkeley "$elf")
    [[ -n "${bss:-}" ]] || { echo "size.sh: could not read section sizes of $elf" >&2; exit 1; }
    if (( text < MIN_TEXT_BYTES )); then
        echo "size.sh: $name image $elf has $text bytes of code (text): no firmware; was it linked without -Tlink.x (build from firmware/board)?" >&2
        exit 1
    fi
    local flash=$((text + data)) ram=$((data + bss))
    echo "$name elf: $elf"
    echo "$name text=$text data=$data bss=$bss"
    echo "$name flash_bytes=$flash (text+data) of $FLASH_BYTES ($((flash * 1000 / FLASH_BYTES / 10)).$((flash * 1000 / FLASH_BYTES % 10))%)"
    echo "$name ram_bytes=$ram (data+bss, stack not included) of $RAM_BYTES ($((ram * 1000 / RAM_BYTES / 10)).$((ram * 1000 / RAM_BYTES % 10))%)"
}

base="${CARGO_TARGET_DIR:-target}"
nucleo_elf="$(build "$base")"
qemu_elf="$(build "$base/qemu" --features qemu)"
report nucleo "$nucleo_elf"
report qemu "$qemu_elf"
