//! Renders a report description (JSON, `evaluation::report::Report`) to a self-contained HTML
//! page, or draws recordings alone:
//!
//! ```text
//! cargo run -p evaluation --example report -- REPORT.json OUT.html
//! cargo run -p evaluation --example report -- --recordings OUT.html A.mcap [B.mcap ...]
//! ```

use evaluation::report::{write_html, Report, RolloutRef};
use std::path::PathBuf;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (report, out) = match args.as_slice() {
        [flag, out, recordings @ ..] if flag == "--recordings" && !recordings.is_empty() => (
            Report {
                title: "Rollouts".into(),
                command: std::env::args().collect::<Vec<_>>().join(" "),
                rollouts: recordings
                    .iter()
                    .map(|p| RolloutRef {
                        path: PathBuf::from(p),
                        label: None,
                    })
                    .collect(),
                ..Default::default()
            },
            PathBuf::from(out),
        ),
        [json, out] => match Report::from_json_file(json.as_ref()) {
            Ok(r) => (r, PathBuf::from(out)),
            Err(e) => {
                eprintln!("{e}");
                std::process::exit(1);
            }
        },
        _ => {
            eprintln!(
                "usage: report REPORT.json OUT.html | report --recordings OUT.html A.mcap [B.mcap ...]"
            );
            std::process::exit(2);
        }
    };
    if let Err(e) = write_html(&report, &out) {
        eprintln!("{e}");
        std::process::exit(1);
    }
    println!("{}", out.display());
}
