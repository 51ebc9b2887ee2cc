//! Command retries: a ground station that hears no COMMAND_ACK sends the
//! same command again with `confirmation` incremented. The retry must get
//! the first result again, not run the command a second time.

use std::collections::HashMap;

/// What identifies "the same command": sender, command id, parameters.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct CommandKey {
    pub from: (u8, u8),
    pub command: u32,
    pub params: [u32; 7],
}

impl CommandKey {
    pub fn new(from: (u8, u8), command: u32, params: [f32; 7]) -> Self {
        CommandKey {
            from,
            command,
            params: params.map(f32::to_bits),
        }
    }
}

/// Remembers each sender's last command of each kind and its result.
/// Only the last one counts: A, B, A from one sender is three commands.
#[derive(Debug, Clone)]
pub struct RetryFilter<R> {
    window: f64,
    last: HashMap<((u8, u8), u32), Entry<R>>,
}

#[derive(Debug, Clone)]
struct Entry<R> {
    params: [u32; 7],
    time: f64,
    confirmation: u8,
    result: R,
}

impl<R: Clone> RetryFilter<R> {
    /// Retries later than `window` seconds after the original run again.
    pub fn new(window: f64) -> Self {
        RetryFilter {
            window,
            last: HashMap::new(),
        }
    }

    /// The earlier result if this is a retry of the sender's last command
    /// of this kind. `confirmation` is None for COMMAND_INT, which has no
    /// such field: the same command again within the window is then a
    /// retry. A copy with an equal, non-zero confirmation (one frame that
    /// arrived over two routes) is a retry too.
    pub fn retry_of(&mut self, key: &CommandKey, confirmation: Option<u8>, now: f64) -> Option<R> {
        let window = self.window;
        self.last.retain(|_, e| now - e.time <= window);
        let e = self.last.get_mut(&(key.from, key.command))?;
        if e.params != key.params {
            return None;
        }
        let again = match confirmation {
            None => true,
            Some(n) => n > e.confirmation || (n == e.confirmation && n > 0),
        };
        if !again {
            return None;
        }
        e.time = now;
        e.confirmation = confirmation.unwrap_or(e.confirmation);
        Some(e.result.clone())
    }

    /// Record a command that was executed, with its (latest) result. A
    /// result that should be tried again (busy, failed) is not recorded by
    /// the caller, so a retry runs it again.
    pub fn record(&mut self, key: CommandKey, confirmation: Option<u8>, now: f64, result: R) {
        self.last.insert(
            (key.from, key.command),
            Entry {
                params: key.params,
                time: now,
                confirmation: confirmation.unwrap_or(0),
                result,
            },
        );
    }

    /// Update the result of a command still in progress.
    pub fn update(&mut self, key: &CommandKey, result: R) {
        if let Some(e) = self.last.get_mut(&(key.from, key.command)) {
            if e.params == key.params {
                e.result = result;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_retry_gets_the_first_result_and_a_new_command_runs() {
        let mut f = RetryFilter::new(5.0);
        let k = CommandKey::new((255, 190), 22, [0.0; 7]);
        assert_eq!(f.retry_of(&k, Some(0), 0.0), None);
        f.record(k, Some(0), 0.0, "accepted");
        assert_eq!(f.retry_of(&k, Some(1), 0.5), Some("accepted"));
        assert_eq!(f.retry_of(&k, Some(2), 1.0), Some("accepted"));
        // The same frame twice (two routes): a retry.
        assert_eq!(f.retry_of(&k, Some(2), 1.1), Some("accepted"));
        // confirmation 0 again is a new command, as are other params or senders.
        assert_eq!(f.retry_of(&k, Some(0), 1.2), None);
        let other = CommandKey::new((255, 190), 22, [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        assert_eq!(f.retry_of(&other, Some(1), 1.2), None);
        let sender = CommandKey::new((254, 190), 22, [0.0; 7]);
        assert_eq!(f.retry_of(&sender, Some(1), 1.2), None);
        // Too late to be a retry.
        assert_eq!(f.retry_of(&k, Some(3), 10.0), None);
        f.record(k, Some(0), 20.0, "in progress");
        f.update(&k, "accepted");
        assert_eq!(f.retry_of(&k, Some(1), 20.1), Some("accepted"));
        // COMMAND_INT has no confirmation: the same command again is a retry.
        let ki = CommandKey::new((255, 190), 300, [0.0; 7]);
        f.record(ki, None, 30.0, "denied");
        assert_eq!(f.retry_of(&ki, None, 30.5), Some("denied"));
        assert_eq!(f.retry_of(&ki, None, 40.0), None);
        // A, B, A from one sender: the third is a new command, not a retry of the first.
        let a = CommandKey::new((255, 190), 211, [1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        let b = CommandKey::new((255, 190), 211, [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        f.record(a, None, 50.0, "closed");
        assert_eq!(f.retry_of(&b, None, 50.5), None);
        f.record(b, None, 50.5, "opened");
        assert_eq!(f.retry_of(&a, None, 51.0), None);
    }
}
