//! Faults of the emulated FCU itself, scripted in time (`[[faults.fcu]]`,
//! at simulated time). A reboot: the FCU goes silent and deaf with its
//! motors off for `boot_s`, then comes up as from power-on (disarmed, its
//! boot mode, default stream rates, MAVLink sequence and time since boot
//! from zero), as a real FCU does after MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN
//! or a brown-out.

use serde::Deserialize;

#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum FcuFault {
    Reboot {
        at: f64,
        /// s from power-off to its first heartbeat.
        #[serde(default = "default_boot_s")]
        boot_s: f64,
    },
}

fn default_boot_s() -> f64 {
    2.0
}

impl FcuFault {
    pub fn at(&self) -> f64 {
        match *self {
            FcuFault::Reboot { at, .. } => at,
        }
    }

    /// Why this fault cannot be used, naming the entry and key.
    pub fn check(&self, i: usize) -> Result<(), String> {
        let FcuFault::Reboot { at, boot_s } = *self;
        if !(at.is_finite() && at >= 0.0) {
            return Err(format!("faults.fcu[{i}].at = {at}: a time in s, ≥ 0"));
        }
        if !(0.0..=60.0).contains(&boot_s) {
            return Err(format!("faults.fcu[{i}].boot_s = {boot_s}: s in [0, 60]"));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_reboot_reads_with_its_default_boot_time_and_bad_ones_are_named() {
        #[derive(Deserialize)]
        struct F {
            fcu: Vec<FcuFault>,
        }
        let f: F = toml::from_str("[[fcu]]\nkind = \"reboot\"\nat = 5.0\n").unwrap();
        assert_eq!(
            f.fcu,
            vec![FcuFault::Reboot {
                at: 5.0,
                boot_s: 2.0
            }]
        );
        let bad = FcuFault::Reboot {
            at: 1.0,
            boot_s: -1.0,
        };
        assert_eq!(
            bad.check(3).unwrap_err(),
            "faults.fcu[3].boot_s = -1: s in [0, 60]"
        );
        assert!(toml::from_str::<F>("[[fcu]]\nkind = \"reboot\"\nat = 5.0\nwhen = 1\n").is_err());
    }
}
