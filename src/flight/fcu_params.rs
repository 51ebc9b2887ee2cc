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

/// A parameter checked, and what values are safe.
#[derive(Debug, Clone, Copy)]
pub struct Check {
    pub name: &'static str,
    pub ok: fn(f32) -> bool,
    /// The advice when it is not (the log's).
    pub advice: &'static str,
    /// The same in a STATUSTEXT's 50 characters, after "NAME=value ".
    pub short: &'static str,
}

/// PX4's offboard-loss parameters.
pub const PX4: [Check; 2] = [
    Check {
        name: "COM_OF_LOSS_T",
        ok: |v| v <= 0.5,
        advice: "set COM_OF_LOSS_T <= 0.5 s: PX4 flies the last setpoint that long",
        short: "unsafe, set <= 0.5",
    },
    Check {
        name: "COM_OBL_RC_ACT",
        // 3 Return, 4 Land, 5 Hold: safe without RC. 0..2 need RC (without
        // it PX4 descends without position hold); 6, 7 drop the vehicle.
        ok: |v| (3.0..=5.0).contains(&v) && v.fract() == 0.0,
        advice: "set COM_OBL_RC_ACT to 5 (Hold) or 4 (Land): others need RC or drop the vehicle",
        short: "unsafe, set 5 Hold/4 Land",
    },
];

/// The checks for an autopilot (ArduPilot's are not written yet).
pub fn checks(profile: Profile) -> &'static [Check] {
    match profile {
        Profile::Px4 => &PX4,
        Profile::Ardupilot => &[],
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
            Finding::Unanswered { name } => format!("FCU {name}: no answer, not checked"),
        }
    }

    /// For a STATUSTEXT (at most 50 characters).
    pub fn short_text(&self) -> String {
        match self {
            Finding::Ok { name, value } => format!("{name}={value} ok"),
            Finding::Unsafe {
                name, value, short, ..
            } => format!("{name}={value} {short}"),
            Finding::Unanswered { name } => format!("{name}: no answer from the FCU"),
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
                continue;
            }
            let fresh = answers
                .get(c.name)
                .filter(|(_, at)| *at >= began)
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
                        Some(Finding::Unanswered { name: c.name })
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

    /// The findings so far (for a ground station asking later).
    pub fn findings(&self) -> impl Iterator<Item = &Finding> {
        self.done.values()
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
                    name: "COM_OF_LOSS_T"
                },
                Finding::Unanswered {
                    name: "COM_OBL_RC_ACT"
                }
            ]
        );
        // ArduPilot: nothing checked yet.
        let mut a = ParamCheck::default();
        assert_eq!(
            a.step(0.0, Profile::Ardupilot, &answers(&[])),
            (vec![], vec![])
        );
    }
}
