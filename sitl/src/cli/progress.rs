//! Progress on stderr for the long offline commands: a bar with the count
//! and the ETA when stderr is a terminal, nothing otherwise (logs and CI
//! stay clean; stdout keeps only the results).

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use std::io::IsTerminal;

/// A bar over `len` `unit`s (hidden unless stderr is a terminal).
pub fn bar(len: u64, label: &str, unit: &str) -> ProgressBar {
    let target = if std::io::stderr().is_terminal() {
        ProgressDrawTarget::stderr()
    } else {
        ProgressDrawTarget::hidden()
    };
    let pb = ProgressBar::with_draw_target(Some(len), target);
    let template =
        format!("{label} [{{bar:40}}] {{pos}}/{{len}} {unit}, {{elapsed}} elapsed, ETA {{eta}}");
    pb.set_style(
        ProgressStyle::with_template(&template)
            .expect("a valid template")
            .progress_chars("#> "),
    );
    pb
}

/// A bar over a simulated time span, fed fractions of it in [0, 1].
pub fn fraction(label: &'static str, seconds: f64) -> impl FnMut(f64) {
    const STEPS: u64 = 1000;
    let pb = bar(STEPS, label, &format!("‰ of {seconds} s"));
    move |f: f64| {
        let pos = (f.clamp(0.0, 1.0) * STEPS as f64) as u64;
        if pos != pb.position() {
            pb.set_position(pos);
        }
        if pos >= STEPS {
            pb.finish();
        }
    }
}
