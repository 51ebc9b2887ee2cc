//! What the companion does when no ground station is heard any more while
//! it flies (`daemon.gcs_loss_action`, as PX4's NAV_DLL_ACT): carry on,
//! hold the pose (pause the trajectory), or land. Decided once per loss;
//! a ground station heard again ends it. Pure: silence and state are
//! arguments.

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Action {
    CarryOn,
    Hold,
    Land,
}

impl Action {
    /// `daemon.gcs_loss_action` / GCS_LOSS_ACT: 0, 1, 2.
    pub fn from_code(c: u8) -> Self {
        match c {
            1 => Action::Hold,
            2 => Action::Land,
            _ => Action::CarryOn,
        }
    }
}

#[derive(Debug, Clone, Default)]
pub struct GcsLossWatch {
    lost: bool,
}

impl GcsLossWatch {
    /// `silent`: s since a trusted ground station was last heard (None:
    /// none ever was, so none was lost). Returns the action to take now,
    /// once per loss, while `flying`.
    pub fn judge(
        &mut self,
        silent: Option<f64>,
        timeout: f64,
        flying: bool,
        action: Action,
    ) -> Option<Action> {
        let silent = silent?;
        if silent < timeout {
            self.lost = false;
            return None;
        }
        if self.lost || !flying {
            return None;
        }
        self.lost = true;
        Some(action)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_lost_ground_station_is_acted_on_once_while_flying_and_forgotten_when_heard() {
        let mut w = GcsLossWatch::default();
        let land = Action::Land;
        assert_eq!(
            w.judge(None, 5.0, true, land),
            None,
            "never heard: nothing lost"
        );
        assert_eq!(w.judge(Some(4.9), 5.0, true, land), None);
        assert_eq!(w.judge(Some(5.0), 5.0, true, land), Some(Action::Land));
        assert_eq!(w.judge(Some(9.0), 5.0, true, land), None, "once");
        // Heard again, then lost again: a new loss.
        assert_eq!(w.judge(Some(0.1), 5.0, true, land), None);
        assert_eq!(
            w.judge(Some(6.0), 5.0, true, Action::Hold),
            Some(Action::Hold)
        );
        // On the ground a silent ground station changes nothing, and a
        // take-off into that silence is not a new loss until heard.
        let mut g = GcsLossWatch::default();
        assert_eq!(g.judge(Some(60.0), 5.0, false, land), None);
        assert_eq!(g.judge(Some(61.0), 5.0, true, land), Some(Action::Land));
        assert_eq!(Action::from_code(0), Action::CarryOn);
        assert_eq!(Action::from_code(2), Action::Land);
    }
}
