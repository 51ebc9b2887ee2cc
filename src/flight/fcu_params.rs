//! What the daemon checks of the FCU's own parameters at connect: the ones
//! that decide what the vehicle does when the companion stops (a crash, a
//! kill, a stall). Pure: it says which PARAM_REQUEST_READ to send and what
//! to report; the FCU's PARAM_VALUE answers arrive through the FCU view.
//!
//! Why: PX4 keeps flying the LAST setpoint for COM_OF_LOSS_T after the
//! companion goes silent, a body-rate command included (with the defaults,
//! 1 s of it: −44° of roll and a crash 5.4 m away, measured), then switches
//! to COM_OBL_RC_ACT's mode, of which several need an RC the vehicle may
//! not have. docs/usage.md, "Flying a real PX4", says what to set.

use crate::config::Profile;
use std::collections::BTreeMap;

/// Ask again after this, s; give up after `TRIES` asks.
pub const ASK_EVERY: f64 = 2.0;
pub const TRIES: u32 = 5;
/// A parameter the daemon sets is set at most this often per connection.
pub const FIXES: u32 = 3;

/// A parameter checked, and what values are safe.
#[derive(Debug, Clone, Copy)]
pub struct Check {
    pub name: &'static str,
    pub ok: fn(f32) -> bool,
    /// The advice when it is not (the log's).
    pub advice: &'static str,
    /// The same in a STATUSTEXT's 50 characters, after "NAME=value ".
    pub short: &'static str,
    /// The value that makes it safe, from the one found (if the daemon
    /// may set it: `set_fcu_params`).
    pub fix: Option<fn(f32) -> f32>,
    /// No take-off until it is found safe.
    pub needed_to_fly: bool,
    /// What no answer means (ArduPilot answers nothing for a name it does
    /// not have), for the STATUSTEXT.
    pub missing: &'static str,
}

/// PX4's offboard-loss parameters.
pub const PX4: [Check; 2] = [
    Check {
        name: "COM_OF_LOSS_T",
        ok: |v| v <= 0.5,
        advice: "set COM_OF_LOSS_T <= 0.5 s: PX4 flies the last setpoint that long",
        short: "unsafe, set <= 0.5",
        fix: None,
        needed_to_fly: false,
        missing: "no answer from the FCU",
    },
    Check {
        name: "COM_OBL_RC_ACT",
        // 3 Return, 4 Land, 5 Hold: safe without RC. 0..2 need RC (without
        // it PX4 descends without position hold); 6, 7 drop the vehicle.
        ok: |v| (3.0..=5.0).contains(&v) && v.fract() == 0.0,
        advice: "set COM_OBL_RC_ACT to 5 (Hold) or 4 (Land): others need RC or drop the vehicle",
        short: "unsafe, set 5 Hold/4 Land",
        fix: None,
        needed_to_fly: false,
        missing: "no answer from the FCU",
    },
];

/// GUID_OPTIONS bit 3: SET_ATTITUDE_TARGET's thrust is thrust. Without it
/// ArduCopter takes the thrust as a climb rate (measured: the vehicle sat
/// at throttle 1.0 with the pitch rate winding up, then flipped).
const GUID_THRUST: u32 = 8;

/// ArduCopter's: what its thrust means, and who lands it when the companion
/// dies (GUID_TIMEOUT only levels it: it hovers in GUIDED_NOGPS until the
/// battery fails otherwise).
pub const ARDUPILOT: [Check; 3] = [
    Check {
        name: "GUID_TIMEOUT",
        ok: |v| v <= 0.5,
        advice: "set GUID_TIMEOUT <= 0.5 s: ArduCopter flies the last setpoint that long, then only levels",
        short: "unsafe, set <= 0.5",
        fix: None,
        needed_to_fly: false,
        missing: "no answer from the FCU",
    },
    Check {
        name: "GUID_OPTIONS",
        ok: |v| v >= 0.0 && (v as u32) & GUID_THRUST != 0,
        advice: "set GUID_OPTIONS bit 3 (+8): without it ArduCopter takes the thrust as a climb rate",
        short: "bit 3 unset",
        fix: Some(|v| ((v.max(0.0) as u32) | GUID_THRUST) as f32),
        needed_to_fly: true,
        missing: "no answer from the FCU",
    },
    Check {
        name: "AMW_ENABLE",
        ok: |v| v >= 0.5,
        advice: "install scripts/ardupilot/companion_watch.lua (SCR_ENABLE=1, AMW_ENABLE=1): without it a dead companion leaves ArduCopter hovering in GUIDED_NOGPS",
        short: "no companion watch: see usage",
        fix: None,
        needed_to_fly: false,
        missing: "no companion watch: see usage",
    },
];

/// The checks for an autopilot.
pub fn checks(profile: Profile) -> &'static [Check] {
    match profile {
        Profile::Px4 => &PX4,
        Profile::Ardupilot => &ARDUPILOT,
    }
}

/// One finding, to log and to say.
#[derive(Debug, Clone, PartialEq)]
pub enum Finding {
    Ok {
        name: &'static str,
        value: f32,
    },
    Unsafe {
        name: &'static str,
        value: f32,
        advice: &'static str,
        short: &'static str,
    },
    /// No answer after all the asks.
    Unanswered {
        name: &'static str,
        missing: &'static str,
    },
}

impl Finding {
    pub fn text(&self) -> String {
        match self {
            Finding::Ok { name, value } => format!("FCU {name} = {value}: ok"),
            Finding::Unsafe {
                name,
                value,
                advice,
                ..
            } => format!("FCU {name} = {value}: {advice}"),
            Finding::Unanswered { name, missing } => {
                format!("FCU {name}: not checked, {missing}")
            }
        }
    }

    /// For a STATUSTEXT (at most 50 characters).
    pub fn short_text(&self) -> String {
        match self {
            Finding::Ok { name, value } => format!("{name}={value} ok"),
            Finding::Unsafe {
                name, value, short, ..
            } => format!("{name}={value} {short}"),
            Finding::Unanswered { name, missing } => format!("{name}: {missing}"),
        }
    }

    pub fn is_warning(&self) -> bool {
        !matches!(self, Finding::Ok { .. })
    }
}

/// The check's progress over one FCU connection.
#[derive(Debug, Clone, Default)]
pub struct ParamCheck {
    asked: BTreeMap<&'static str, (u32, f64)>,
    done: BTreeMap<&'static str, Finding>,
    /// When this connection's check began: older answers are another
    /// connection's (the FCU may have been reconfigured since).
    began: Option<f64>,
    /// Parameters set by the daemon: how often, and when last (judged
    /// again on an answer after that).
    set_at: BTreeMap<&'static str, (u32, f64)>,
}

impl ParamCheck {
    /// At `t` with the FCU's answers so far: the names to ask for now and
    /// the findings that are new.
    pub fn step(
        &mut self,
        t: f64,
        profile: Profile,
        answers: &BTreeMap<String, (f32, f64)>,
    ) -> (Vec<&'static str>, Vec<Finding>) {
        let (mut ask, mut found) = (Vec::new(), Vec::new());
        let began = *self.began.get_or_insert(t);
        for c in checks(profile) {
            if self.done.contains_key(c.name) {
                if !(c.needed_to_fly && self.changed(c.name, answers)) {
                    continue;
                }
                // A parameter a flight depends on changed (a ground station,
                // a parameter file): judged again.
                self.done.remove(c.name);
            }
            let since = self.set_at.get(c.name).map_or(began, |s| s.1);
            let fresh = answers
                .get(c.name)
                .filter(|(_, at)| *at >= since)
                .map(|(v, _)| v);
            let finding = match fresh {
                Some(&value) if (c.ok)(value) => Some(Finding::Ok {
                    name: c.name,
                    value,
                }),
                Some(&value) => Some(Finding::Unsafe {
                    name: c.name,
                    value,
                    advice: c.advice,
                    short: c.short,
                }),
                None => {
                    let (n, last) = self.asked.get(c.name).copied().unwrap_or((0, f64::MIN));
                    if t - last < ASK_EVERY {
                        None
                    } else if n >= TRIES {
                        Some(Finding::Unanswered {
                            name: c.name,
                            missing: c.missing,
                        })
                    } else {
                        self.asked.insert(c.name, (n + 1, t));
                        ask.push(c.name);
                        None
                    }
                }
            };
            if let Some(f) = finding {
                self.done.insert(c.name, f.clone());
                found.push(f);
            }
        }
        (ask, found)
    }

    /// An answer newer than the finding, with another value.
    fn changed(&self, name: &str, answers: &BTreeMap<String, (f32, f64)>) -> bool {
        let judged = match self.done.get(name) {
            Some(Finding::Ok { value, .. } | Finding::Unsafe { value, .. }) => *value,
            _ => return answers.contains_key(name),
        };
        answers.get(name).is_some_and(|(v, _)| *v != judged)
    }

    /// The findings so far (for a ground station asking later).
    pub fn findings(&self) -> impl Iterator<Item = &Finding> {
        self.done.values()
    }

    /// For an unsafe finding the daemon may correct: the value to set
    /// (at most `FIXES` times a connection, `ASK_EVERY` apart: a value that
    /// does not take is reported, not fought over). Judged again on the
    /// FCU's answer to the write.
    pub fn fix(&mut self, t: f64, profile: Profile, f: &Finding) -> Option<(&'static str, f32)> {
        let Finding::Unsafe { name, value, .. } = f else {
            return None;
        };
        let c = checks(profile).iter().find(|c| c.name == *name)?;
        let fixed = (c.fix?)(*value);
        let (n, last) = self
            .set_at
            .get(name)
            .copied()
            .unwrap_or((0, f64::NEG_INFINITY));
        if n >= FIXES || t - last < ASK_EVERY {
            return None;
        }
        self.set_at.insert(name, (n + 1, t));
        self.done.remove(name);
        self.asked.insert(name, (0, t));
        Some((name, fixed))
    }

    /// Whether `name` was found safe on this connection.
    pub fn is_ok(&self, name: &str) -> bool {
        matches!(self.done.get(name), Some(Finding::Ok { .. }))
    }

    /// Why a take-off must wait for the FCU's parameters, if it must.
    pub fn not_ready_to_fly(&self, profile: Profile) -> Option<String> {
        checks(profile)
            .iter()
            .filter(|c| c.needed_to_fly)
            .find_map(|c| match self.done.get(c.name) {
                Some(Finding::Ok { .. }) => None,
                Some(f) => Some(f.short_text()),
                None => Some(format!("{} not read yet", c.name)),
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Answers that arrived at t = 0.5.
    fn answers(kv: &[(&str, f32)]) -> BTreeMap<String, (f32, f64)> {
        kv.iter().map(|(k, v)| (k.to_string(), (*v, 0.5))).collect()
    }

    #[test]
    fn answers_from_before_the_connection_are_not_taken() {
        let mut c = ParamCheck::default();
        // A new connection at t = 1: the values heard at 0.5 are the old one's.
        let old = answers(&[("COM_OF_LOSS_T", 1.0), ("COM_OBL_RC_ACT", 0.0)]);
        let (ask, found) = c.step(1.0, Profile::Px4, &old);
        assert_eq!(ask.len(), 2);
        assert!(found.is_empty());
    }

    #[test]
    fn px4s_parameters_are_asked_for_then_judged_once() {
        let mut c = ParamCheck::default();
        let (ask, found) = c.step(0.0, Profile::Px4, &answers(&[]));
        assert_eq!(ask, vec!["COM_OF_LOSS_T", "COM_OBL_RC_ACT"]);
        assert!(found.is_empty());
        // Not again before ASK_EVERY.
        assert_eq!(c.step(1.0, Profile::Px4, &answers(&[])).0.len(), 0);
        // PX4's defaults: both unsafe.
        let (ask, found) = c.step(
            1.5,
            Profile::Px4,
            &answers(&[("COM_OF_LOSS_T", 1.0), ("COM_OBL_RC_ACT", 0.0)]),
        );
        assert!(ask.is_empty());
        assert_eq!(found.len(), 2);
        assert!(found.iter().all(Finding::is_warning));
        assert!(
            found[0]
                .text()
                .contains("COM_OF_LOSS_T = 1: set COM_OF_LOSS_T <= 0.5 s"),
            "{}",
            found[0].text()
        );
        // Judged once.
        let (_, again) = c.step(
            10.0,
            Profile::Px4,
            &answers(&[("COM_OF_LOSS_T", 1.0), ("COM_OBL_RC_ACT", 0.0)]),
        );
        assert!(again.is_empty());
        assert_eq!(c.findings().count(), 2);
    }

    #[test]
    fn safe_values_pass_and_every_unsafe_action_is_named() {
        let ok = |name: &str, v: f32| {
            PX4.iter()
                .find(|c| c.name == name)
                .map(|c| (c.ok)(v))
                .unwrap()
        };
        assert!(ok("COM_OF_LOSS_T", 0.3) && ok("COM_OF_LOSS_T", 0.5) && !ok("COM_OF_LOSS_T", 0.51));
        for (v, safe) in [
            (0.0, false),
            (1.0, false),
            (2.0, false),
            (3.0, true),
            (4.0, true),
            (5.0, true),
            (6.0, false),
            (7.0, false),
            (4.5, false),
        ] {
            assert_eq!(ok("COM_OBL_RC_ACT", v), safe, "{v}");
        }
        let mut c = ParamCheck::default();
        c.step(0.0, Profile::Px4, &answers(&[]));
        let (_, found) = c.step(
            0.1,
            Profile::Px4,
            &answers(&[("COM_OF_LOSS_T", 0.3), ("COM_OBL_RC_ACT", 5.0)]),
        );
        assert!(found.iter().all(|f| !f.is_warning()), "{found:?}");
    }

    #[test]
    fn an_fcu_that_never_answers_is_reported_after_the_last_ask() {
        let mut c = ParamCheck::default();
        let mut asks = 0;
        let mut found = Vec::new();
        for k in 0..40 {
            let (a, f) = c.step(k as f64 * 0.5, Profile::Px4, &answers(&[]));
            asks += a.len();
            found.extend(f);
        }
        assert_eq!(asks, 2 * TRIES as usize);
        assert_eq!(
            found,
            vec![
                Finding::Unanswered {
                    name: "COM_OF_LOSS_T",
                    missing: "no answer from the FCU"
                },
                Finding::Unanswered {
                    name: "COM_OBL_RC_ACT",
                    missing: "no answer from the FCU"
                }
            ]
        );
    }

    #[test]
    fn arducopters_thrust_option_is_set_once_and_judged_on_the_answer() {
        let mut c = ParamCheck::default();
        let p = Profile::Ardupilot;
        let (ask, _) = c.step(0.0, p, &answers(&[]));
        assert_eq!(ask, vec!["GUID_TIMEOUT", "GUID_OPTIONS", "AMW_ENABLE"]);
        assert_eq!(
            c.not_ready_to_fly(p).as_deref(),
            Some("GUID_OPTIONS not read yet")
        );
        // Stock GUID_OPTIONS = 0 (answered at 0.5): unsafe, blocks a take-off.
        let stock = answers(&[("GUID_OPTIONS", 0.0)]);
        let (_, found) = c.step(1.0, p, &stock);
        assert!(found[0].is_warning());
        assert!(c.not_ready_to_fly(p).unwrap().contains("GUID_OPTIONS=0"));
        // The fix keeps the other bits: 5 -> 13.
        let five = Finding::Unsafe {
            name: "GUID_OPTIONS",
            value: 5.0,
            advice: "",
            short: "",
        };
        assert_eq!(c.fix(1.0, p, &five), Some(("GUID_OPTIONS", 13.0)));
        assert_eq!(c.fix(1.1, p, &five), None, "not again at once");
        // The old answer (0.5) is not taken again; the answer to the write is.
        assert!(c.step(1.2, p, &stock).1.iter().all(|f| !matches!(
            f,
            Finding::Unsafe {
                name: "GUID_OPTIONS",
                ..
            }
        )));
        let mut after = answers(&[]);
        after.insert("GUID_OPTIONS".into(), (13.0, 1.3));
        let (_, found) = c.step(1.4, p, &after);
        assert!(found.contains(&Finding::Ok {
            name: "GUID_OPTIONS",
            value: 13.0
        }));
        assert_eq!(c.not_ready_to_fly(p), None);
        // A ground station clears bit 3 later: judged again, and blocks.
        let mut cleared = after.clone();
        cleared.insert("GUID_OPTIONS".into(), (5.0, 20.0));
        let (_, found) = c.step(20.1, p, &cleared);
        assert!(
            matches!(found[..], [Finding::Unsafe { name: "GUID_OPTIONS", value, .. }] if value == 5.0),
            "{found:?}"
        );
        assert!(c.not_ready_to_fly(p).is_some());
        // Set again (a third time at most), not a fourth.
        assert!(c.fix(20.1, p, &found[0]).is_some());
        assert!(c.fix(30.0, p, &found[0]).is_some());
        assert_eq!(c.fix(40.0, p, &found[0]), None);
        // The companion watch is reported, but a take-off does not wait for it.
        assert!(ARDUPILOT
            .iter()
            .any(|c| c.name == "AMW_ENABLE" && !c.needed_to_fly));
        // PX4 findings never block.
        assert_eq!(ParamCheck::default().not_ready_to_fly(Profile::Px4), None);
    }
}
