//! The command protocol around the core's commands: retries answered from
//! the first result, COMMAND_ACK before anything the command says, long
//! commands (take-off, landing, a trajectory selection being saved)
//! reported IN_PROGRESS once a second until their final result.

use super::{CommandRequest, ParamRequest};
use aeromanip::flight::cmd::{self, Now};
use aeromanip::flight::{Companion, Outbox};
use aeromanip::mav::dialect::*;
use aeromanip::mav::retry::{CommandKey, RetryFilter};
use aeromanip::mav::{MavMessage, COMPANION_COMPONENT};
use aeromanip::supervisor::State;
use tokio::sync::{mpsc, oneshot};

/// A retry later than this after the original is a new command, s.
const RETRY_WINDOW: f64 = 5.0;
/// IN_PROGRESS reports are this far apart (wall and flight time), s.
const REPORT_EVERY: f64 = 1.0;

/// A command answered IN_PROGRESS whose final result is still to come.
struct LongOp {
    command: MavCmd,
    key: CommandKey,
    from: (u8, u8),
    reply: Option<oneshot::Sender<MavResult>>,
    /// When progress was last reported: the companion's clock and the
    /// control clock.
    last_report: f64,
    last_report_t: f64,
}

pub struct Desk {
    retries: RetryFilter<MavResult>,
    /// Take-off or landing.
    flight_op: Option<LongOp>,
    /// A trajectory selection waiting for the parameter service; its own
    /// slot, so it never cancels a take-off or a landing.
    param_op: Option<(LongOp, oneshot::Receiver<bool>)>,
    params_tx: mpsc::Sender<ParamRequest>,
}

pub fn ack(command: MavCmd, result: MavResult, progress: u8, to: (u8, u8)) -> MavMessage {
    MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
        command,
        result,
        progress,
        result_param2: 0,
        target_system: to.0,
        target_component: to.1,
    })
}

impl Desk {
    pub fn new(params_tx: mpsc::Sender<ParamRequest>) -> Self {
        Desk {
            retries: RetryFilter::new(RETRY_WINDOW),
            flight_op: None,
            param_op: None,
            params_tx,
        }
    }

    /// One command: its ACK and then what it said go to `out.to_gcs`.
    pub fn handle(
        &mut self,
        req: CommandRequest,
        core: &mut Companion,
        now: &Now,
        wall: f64,
        out: &mut Outbox,
    ) {
        let c = &req.cmd;
        let params = [
            c.param1, c.param2, c.param3, c.param4, c.param5, c.param6, c.param7,
        ];
        let key = CommandKey::new(req.from, c.command as u32, params);
        let confirmation = (!req.int).then_some(c.confirmation);
        if !cmd::idempotent(c.command) {
            if let Some(r) = self.retries.retry_of(&key, confirmation, wall) {
                tracing::info!(command = ?c.command, confirmation = c.confirmation, result = ?r, "retry of a command already handled: answered, not run again");
                out.to_gcs.push(ack(c.command, r, 0, req.from));
                if let Some(tx) = req.reply {
                    let _ = tx.send(r);
                }
                return;
            }
        }
        let mut said = Outbox::default();
        let (result, saving) = self.run(c, core, now, req.from, &mut said);
        // Busy or failed: a retry should run it again.
        if !matches!(
            result,
            MavResult::MAV_RESULT_TEMPORARILY_REJECTED | MavResult::MAV_RESULT_FAILED
        ) {
            self.retries.record(key, confirmation, wall, result);
        }
        out.to_gcs.push(ack(c.command, result, 0, req.from));
        out.to_gcs.append(&mut said.to_gcs);
        out.to_fcu.append(&mut said.to_fcu);
        if result != MavResult::MAV_RESULT_IN_PROGRESS {
            if let Some(r) = req.reply {
                let _ = r.send(result);
            }
            return;
        }
        let op = LongOp {
            command: c.command,
            key,
            from: req.from,
            reply: req.reply,
            last_report: wall,
            last_report_t: now.t,
        };
        if let Some(rx) = saving {
            self.param_op = Some((op, rx));
        } else if let Some(old) = self.flight_op.replace(op) {
            // A new long operation supersedes the running one.
            self.finish(old, MavResult::MAV_RESULT_CANCELLED, out);
        }
    }

    /// The core's command, and the parameter write it may ask for (the
    /// receiver says when that is saved).
    fn run(
        &mut self,
        c: &COMMAND_LONG_DATA,
        core: &mut Companion,
        now: &Now,
        from: (u8, u8),
        said: &mut Outbox,
    ) -> (MavResult, Option<oneshot::Receiver<bool>>) {
        let busy = |why: &str, said: &mut Outbox| {
            let r = cmd::refuse(
                c.command,
                MavResult::MAV_RESULT_TEMPORARILY_REJECTED,
                why,
                said,
            );
            (r.result, None)
        };
        let reply = core.command(c, now, said);
        let Some(w) = reply.save else {
            return (reply.result, None);
        };
        // Refused after all: what the command would have announced is not said.
        if self.param_op.is_some() {
            said.to_gcs.clear();
            return busy("a selection is being saved", said);
        }
        let (tx, rx) = oneshot::channel();
        let set = MavMessage::PARAM_SET(PARAM_SET_DATA {
            param_value: w.value,
            target_system: 0,
            target_component: COMPANION_COMPONENT,
            param_id: w.id.into(),
            param_type: MavParamType::MAV_PARAM_TYPE_INT32,
        });
        let req = ParamRequest {
            msg: set,
            from,
            done: Some(tx),
        };
        if self.params_tx.try_send(req).is_err() {
            said.to_gcs.clear();
            return busy("parameter service busy", said);
        }
        (reply.result, Some(rx))
    }

    fn finish(&mut self, op: LongOp, result: MavResult, out: &mut Outbox) {
        tracing::info!(command = ?op.command, ?result, "command finished");
        self.retries.update(&op.key, result);
        out.to_gcs.push(ack(op.command, result, 100, op.from));
        if let Some(r) = op.reply {
            let _ = r.send(result);
        }
    }

    /// Final results of long commands, or their IN_PROGRESS reports.
    pub fn progress(&mut self, core: &Companion, t: f64, wall: f64, out: &mut Outbox) {
        if let Some((_, rx)) = self.param_op.as_mut() {
            let outcome = match rx.try_recv() {
                Ok(true) => Some(MavResult::MAV_RESULT_ACCEPTED),
                Ok(false) => Some(MavResult::MAV_RESULT_DENIED),
                Err(oneshot::error::TryRecvError::Empty) => None,
                Err(oneshot::error::TryRecvError::Closed) => Some(MavResult::MAV_RESULT_FAILED),
            };
            if let Some(r) = outcome {
                let (op, _) = self.param_op.take().expect("checked above");
                self.finish(op, r, out);
            }
        }
        let Some(op) = &mut self.flight_op else {
            return;
        };
        let state = core.state();
        let outcome = match op.command {
            MavCmd::MAV_CMD_NAV_TAKEOFF => match state {
                State::TakingOff => None,
                State::Hovering | State::Tracking | State::Holding => {
                    Some(MavResult::MAV_RESULT_ACCEPTED)
                }
                _ => Some(MavResult::MAV_RESULT_FAILED),
            },
            _ => match state {
                State::Landing => None,
                State::Idle => Some(MavResult::MAV_RESULT_ACCEPTED),
                _ => Some(MavResult::MAV_RESULT_FAILED),
            },
        };
        if let Some(r) = outcome {
            let op = self.flight_op.take().expect("checked above");
            self.finish(op, r, out);
            return;
        }
        // Every second of wall time, so a ground station knows the command
        // lives, and every second of flight, so a lockstep run reports as a
        // real-time one does however fast it goes.
        if wall - op.last_report >= REPORT_EVERY || t - op.last_report_t >= REPORT_EVERY {
            op.last_report = wall;
            op.last_report_t = t;
            // Landing is the FCU's: how far is not known here.
            let progress = core.takeoff_percent(t).unwrap_or(u8::MAX);
            out.to_gcs.push(ack(
                op.command,
                MavResult::MAV_RESULT_IN_PROGRESS,
                progress,
                op.from,
            ));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use aeromanip::config::Config;
    use aeromanip::flight::telemetry::LoopTiming;
    use aeromanip::flight::FcuView;
    use aeromanip::trajectory::parse_trajectory;

    fn companion() -> Companion {
        let t = [
            include_str!("../../config/trajectories/helix_fixed.toml"),
            include_str!("../../config/trajectories/point_to_point.toml"),
        ]
        .iter()
        .map(|t| parse_trajectory(t, "t").unwrap())
        .collect();
        Companion::new(Config::embedded(), t)
    }

    fn user_1(index: f32, confirmation: u8) -> CommandRequest {
        CommandRequest {
            cmd: COMMAND_LONG_DATA {
                param1: index,
                command: MavCmd::MAV_CMD_USER_1,
                target_component: COMPANION_COMPONENT,
                confirmation,
                ..Default::default()
            },
            from: (255, 190),
            reply: None,
            int: false,
        }
    }

    /// What the ground station gets for one command: ACK result first?, texts.
    fn handle(desk: &mut Desk, c: &mut Companion, req: CommandRequest) -> (MavResult, Vec<String>) {
        let view = FcuView::new(9.81);
        let now = Now {
            t: 1.0,
            status: c.observe(&view, 1.0, true),
            view: &view,
            time_boot_ms: 1000,
            timing: LoopTiming::default(),
        };
        let mut out = Outbox::default();
        desk.handle(req, c, &now, 1.0, &mut out);
        let MavMessage::COMMAND_ACK(a) = &out.to_gcs[0] else {
            panic!("the ACK comes first: {:?}", out.to_gcs)
        };
        let texts = out.to_gcs[1..]
            .iter()
            .filter_map(|m| match m {
                MavMessage::STATUSTEXT(s) => Some(s.text.to_str().unwrap_or("").to_string()),
                _ => None,
            })
            .collect();
        (a.result, texts)
    }

    #[test]
    fn a_selection_waits_for_the_parameter_service_and_busy_says_only_why() {
        let (tx, mut rx) = mpsc::channel(1);
        let mut desk = Desk::new(tx);
        let mut c = companion();
        let (r, texts) = handle(&mut desk, &mut c, user_1(1.0, 0));
        assert_eq!(r, MavResult::MAV_RESULT_IN_PROGRESS);
        assert_eq!(texts.len(), 1);
        assert!(texts[0].starts_with("selecting trajectory 1"), "{texts:?}");
        // A second selection while the first is saved: refused, nothing announced.
        let (r, texts) = handle(&mut desk, &mut c, user_1(0.0, 0));
        assert_eq!(r, MavResult::MAV_RESULT_TEMPORARILY_REJECTED);
        assert_eq!(texts, vec!["USER_1 rejected: a selection is being saved"]);
        // A bad index is the command's own refusal, whatever is pending.
        let (r, _) = handle(&mut desk, &mut c, user_1(9.0, 0));
        assert_eq!(r, MavResult::MAV_RESULT_DENIED);
        // Saved: the long command finishes ACCEPTED with progress 100.
        let req = rx.try_recv().unwrap();
        req.done.unwrap().send(true).unwrap();
        let mut out = Outbox::default();
        desk.progress(&c, 1.0, 1.1, &mut out);
        let Some(MavMessage::COMMAND_ACK(a)) = out.to_gcs.first() else {
            panic!("{:?}", out.to_gcs)
        };
        assert_eq!(
            (a.result, a.progress),
            (MavResult::MAV_RESULT_ACCEPTED, 100)
        );
        // The service's queue full: refused without "selecting ...".
        let (tx, _rx) = mpsc::channel(1);
        tx.try_send(ParamRequest {
            msg: MavMessage::HEARTBEAT(Default::default()),
            from: (0, 0),
            done: None,
        })
        .unwrap();
        let mut desk = Desk::new(tx);
        let (r, texts) = handle(&mut desk, &mut c, user_1(1.0, 0));
        assert_eq!(r, MavResult::MAV_RESULT_TEMPORARILY_REJECTED);
        assert_eq!(texts, vec!["USER_1 rejected: parameter service busy"]);
    }

    #[test]
    fn a_retry_gets_the_first_result_without_running_again() {
        let (tx, _rx) = mpsc::channel(4);
        let mut desk = Desk::new(tx);
        let mut c = companion();
        let (r, texts) = handle(&mut desk, &mut c, user_1(-1.0, 0));
        assert_eq!((r, texts.len()), (MavResult::MAV_RESULT_ACCEPTED, 2));
        let (r, texts) = handle(&mut desk, &mut c, user_1(-1.0, 1));
        assert_eq!(r, MavResult::MAV_RESULT_ACCEPTED);
        assert!(texts.is_empty(), "run again: {texts:?}");
    }
}
