//! The JSON shapes of the stage's answers, in host units, as `zfocus stage --json`
//! prints them and the service (`zfocus serve`) answers them: one definition for both,
//! so a script reads the same fields from either.

use serde::Serialize;
use zfocus_protocol::LinkStats;

use crate::{AxisDescription, AxisKind, AxisState, Fault, StageInfo, StageStatus};

/// One axis of `stage info --json`.
#[derive(Debug, Clone, Serialize)]
pub struct AxisDescriptionJson {
    /// `axis`.
    pub axis: &'static str,
    /// `kind`.
    pub kind: &'static str,
    /// `min_um`.
    pub min_um: f64,
    /// `max_um`.
    pub max_um: f64,
    /// `resolution_um`.
    pub resolution_um: f64,
    /// `max_speed_um_per_s`.
    pub max_speed_um_per_s: f64,
    /// `needs_homing`.
    pub needs_homing: bool,
}

/// One axis of `stage status --json`.
#[derive(Debug, Clone, Serialize)]
pub struct AxisStateJson {
    /// `axis`.
    pub axis: &'static str,
    /// `position_um`.
    pub position_um: f64,
    /// `target_um`.
    pub target_um: f64,
    /// `speed_um_per_s`.
    pub speed_um_per_s: f64,
    /// `moving`.
    pub moving: bool,
    /// `homed`.
    pub homed: bool,
    /// `fault`.
    pub fault: Option<&'static str>,
}

/// The link counters of `stage status --json`.
#[derive(Debug, Clone, Serialize)]
pub struct LinkStatsJson {
    /// `frames_ok`.
    pub frames_ok: u32,
    /// `crc_errors`.
    pub crc_errors: u32,
    /// `bad_frames`.
    pub bad_frames: u32,
    /// `undecodable`.
    pub undecodable: u32,
    /// `retransmissions`.
    pub retransmissions: u32,
}

/// `stage status --json` (and the service's `GET /api/status`).
#[derive(Debug, Clone, Serialize)]
pub struct StatusJson {
    /// `controller_time_s`.
    pub controller_time_s: f64,
    /// `axes`.
    pub axes: Vec<AxisStateJson>,
    /// `faults`.
    pub faults: Vec<&'static str>,
    /// `link`.
    pub link: LinkStatsJson,
}

/// The JSON name of an axis kind.
pub fn kind_name(kind: AxisKind) -> &'static str {
    match kind {
        AxisKind::Piezo => "piezo",
        AxisKind::Stepper => "stepper",
    }
}

/// The JSON shape of one axis description.
pub fn axis_description_json(a: &AxisDescription) -> AxisDescriptionJson {
    AxisDescriptionJson {
        axis: a.axis.name(),
        kind: kind_name(a.kind),
        min_um: a.min_um,
        max_um: a.max_um,
        resolution_um: a.resolution_um,
        max_speed_um_per_s: a.max_speed_um_per_s,
        needs_homing: a.needs_homing,
    }
}

/// The JSON shape of one axis state.
pub fn axis_state_json(a: &AxisState) -> AxisStateJson {
    AxisStateJson {
        axis: a.axis.name(),
        position_um: a.position_um,
        target_um: a.target_um,
        speed_um_per_s: a.speed_um_per_s,
        moving: a.moving,
        homed: a.homed,
        fault: a.fault.map(Fault::name),
    }
}

/// The JSON shape of the link counters.
pub fn link_json(l: &LinkStats) -> LinkStatsJson {
    LinkStatsJson {
        frames_ok: l.frames_ok,
        crc_errors: l.crc_errors,
        bad_frames: l.bad_frames,
        undecodable: l.undecodable,
        retransmissions: l.retransmissions,
    }
}

/// The JSON shape of a status.
pub fn status_json(s: &StageStatus) -> StatusJson {
    StatusJson {
        controller_time_s: s.controller_time_s,
        axes: s.axes.iter().map(axis_state_json).collect(),
        faults: s.faults.iter().map(|f| f.name()).collect(),
        link: link_json(&s.link),
    }
}

/// `stage info --json`'s fields (without the command's own `command`, `port`, `sim`).
pub fn info_json(info: &StageInfo) -> serde_json::Value {
    serde_json::json!({
        "firmware": info.firmware.to_string(),
        "protocol_version": info.protocol_version,
        "watchdog_timeout_s": info.watchdog_timeout_s,
        "axes": info.axes.iter().map(axis_description_json).collect::<Vec<_>>(),
    })
}
