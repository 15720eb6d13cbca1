//! What `zfocus sim` prints: one line of text, or exactly one JSON object on stdout.

use std::io::Write as _;

use super::shared::SimReport;

/// The JSON object for `report`.
pub fn report_json(r: &SimReport) -> serde_json::Value {
    serde_json::json!({
        "command": format!("sim {}", r.command),
        "scenes": r.scenes,
        "frames": r.frames,
        "width_px": r.width_px,
        "height_px": r.height_px,
        "bit_depth": r.bit_depth,
        "pixel_um": r.pixel_um,
        "defocus_min_um": r.defocus_range_um.0,
        "defocus_max_um": r.defocus_range_um.1,
        "files": r.files.iter().map(|p| p.display().to_string()).collect::<Vec<_>>(),
        "elapsed_s": r.elapsed_s,
    })
}

/// The text for `report`, newline-terminated.
pub fn human(r: &SimReport) -> String {
    let files: Vec<String> = r.files.iter().map(|p| p.display().to_string()).collect();
    let what = if r.frames == 1 { "frame" } else { "frames" };
    let (lo, hi) = (um(r.defocus_range_um.0), um(r.defocus_range_um.1));
    let range = if lo == hi {
        format!("defocus {lo} um")
    } else {
        format!("defocus {lo} .. {hi} um")
    };
    format!(
        "sim {}: {} {what} of {} ({}x{} px, {}-bit, {} um/px, {range}) -> {} in {:.2} s\n",
        r.command,
        r.frames,
        r.scenes.join(", "),
        r.width_px,
        r.height_px,
        r.bit_depth,
        um(r.pixel_um),
        files.join(", "),
        r.elapsed_s
    )
}

/// A length for text: at most four decimals (0.1 nm), trailing zeros dropped.
fn um(x: f64) -> String {
    let s = format!("{x:.4}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" {
        "0".to_owned()
    } else {
        s.to_owned()
    }
}

/// Prints `report` as text or as one JSON object.
pub fn print_report(report: &SimReport, json: bool) {
    let mut out = std::io::stdout().lock();
    // A closed stdout (e.g. `| head`) is not worth a panic.
    let _ = if json {
        writeln!(out, "{}", report_json(report))
    } else {
        out.write_all(human(report).as_bytes())
    };
}

#[cfg(test)]
mod tests {
    use std::path::PathBuf;

    use super::*;

    fn report() -> SimReport {
        SimReport {
            command: "stack",
            scenes: vec!["platform-a"],
            frames: 3,
            width_px: 256,
            height_px: 256,
            bit_depth: 8,
            pixel_um: 0.065,
            files: vec![PathBuf::from("s.tif"), PathBuf::from("s.csv")],
            defocus_range_um: (-1.0, 1.0),
            elapsed_s: 0.5,
        }
    }

    #[test]
    fn json_names_the_command_and_files() {
        let v = report_json(&report());
        assert_eq!(v["command"], "sim stack");
        assert_eq!(v["frames"], 3);
        assert_eq!(v["files"][1], "s.csv");
        assert_eq!(v["defocus_min_um"], -1.0);
    }

    #[test]
    fn lengths_print_to_a_tenth_of_a_nanometre() {
        assert_eq!(um(1.9998420884076322), "1.9998");
        assert_eq!(um(-120.0), "-120");
        assert_eq!(um(-0.00001), "0");
        assert_eq!(um(0.065), "0.065");
    }

    #[test]
    fn text_is_one_line() {
        assert_eq!(
            human(&report()),
            "sim stack: 3 frames of platform-a (256x256 px, 8-bit, 0.065 um/px, defocus -1 .. 1 um) -> s.tif, s.csv in 0.50 s\n"
        );
    }
}
