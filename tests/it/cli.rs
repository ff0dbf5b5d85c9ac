//! The `raceline` binary end to end.

use std::process::Command;

fn raceline() -> Command {
    Command::new(env!("CARGO_BIN_EXE_raceline"))
}

/// Run `raceline` with `args`, assert it succeeded, and return its stdout.
fn run_ok(args: &[&std::ffi::OsStr]) -> Vec<u8> {
    let out = raceline().args(args).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out.stdout
}

/// Run `raceline` with `args`, assert it exited with `code`, and return its stdout and stderr.
fn run_fails<S: AsRef<std::ffi::OsStr>>(
    args: impl IntoIterator<Item = S>,
    code: i32,
) -> (Vec<u8>, String) {
    let out = raceline().args(args).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(out.status.code(), Some(code), "{err}");
    (out.stdout, err)
}

#[test]
fn optimize_without_a_track_runs_the_demo_circuit_and_prints_the_table() {
    let out = raceline().arg("optimize").output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(
        text.contains("lap time (s)") && text.contains("optimized") && text.contains("reference"),
        "{text}"
    );
}

/// With its stderr pipe closed (the reader gone), `-v`'s log lines are dropped: the command
/// still prints its result and succeeds. It once panicked (exit 101): tracing-subscriber
/// reported each failed write with `eprintln!` to that same stderr.
#[test]
fn a_closed_stderr_pipe_drops_the_log_lines_and_the_command_still_succeeds() {
    let mut child = raceline()
        .args(["-v", "optimize"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stderr.take());
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "{}", out.status);
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(text.contains("lap time (s)"), "{text}");
}

#[test]
fn json_output_is_the_result_document_and_csv_output_is_tums_raceline_format() {
    let dir = std::env::temp_dir().join(format!("raceline-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let csv = dir.join("line.csv");
    let stdout = run_ok(&[
        "optimize".as_ref(),
        "--json".as_ref(),
        "--out".as_ref(),
        csv.as_os_str(),
    ]);
    let doc: serde_json::Value = serde_json::from_slice(&stdout).unwrap();
    for key in [
        "spline",
        "path",
        "metrics",
        "reference",
        "solver",
        "timings_ms",
        "max_track_limit_violation_m",
    ] {
        assert!(doc.get(key).is_some(), "missing {key}");
    }
    for key in [
        "s_m",
        "x_m",
        "y_m",
        "psi_rad",
        "kappa_radpm",
        "vx_mps",
        "ax_mps2",
        "n_m",
    ] {
        assert!(
            doc["path"][key].as_array().is_some_and(|a| !a.is_empty()),
            "path.{key}"
        );
    }
    assert_eq!(doc["spline"]["degree"], 3);
    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines = text.lines();
    assert_eq!(
        lines.next().unwrap(),
        "# s_m,x_m,y_m,psi_rad,kappa_radpm,vx_mps,ax_mps2"
    );
    assert_eq!(lines.count(), doc["path"]["s_m"].as_array().unwrap().len());
    // evaluating our own output gives our own lap time back
    let stdout = run_ok(&["evaluate".as_ref(), "--json".as_ref(), csv.as_os_str()]);
    let ev: serde_json::Value = serde_json::from_slice(&stdout).unwrap();
    let (a, b) = (
        ev["metrics"]["lap_time_s"].as_f64().unwrap(),
        doc["metrics"]["lap_time_s"].as_f64().unwrap(),
    );
    assert!((a / b - 1.0).abs() < 2e-3, "{a} vs {b}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bad_input_is_an_error_message_and_exit_code_not_a_panic() {
    let dir = std::env::temp_dir().join(format!("raceline-cli-bad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bad = dir.join("bad.csv");
    std::fs::write(
        &bad,
        "# x_m,y_m,w_tr_right_m,w_tr_left_m\n0,0,5,5\n5,0,5,abc\n",
    )
    .unwrap();
    let (_, err) = run_fails(["optimize".as_ref(), bad.as_os_str()], 2);
    assert!(
        err.starts_with("error: ") && err.contains("line 3") && err.contains("abc"),
        "{err}"
    );
    assert!(!err.contains("panicked"));
    let (_, err) = run_fails(["optimize", "--step-m", "-1"], 2);
    assert!(err.contains("step_m"));
    let out = raceline()
        .arg("optimize")
        .arg(dir.join("missing.csv"))
        .output()
        .unwrap();
    assert_ne!(out.status.code(), Some(0));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn objective_lap_time_is_a_flag_in_either_spelling_and_reaches_the_core() {
    let run = |spelling: &str| -> serde_json::Value {
        let stdout = run_ok(&[
            "optimize".as_ref(),
            "--json".as_ref(),
            "--objective".as_ref(),
            spelling.as_ref(),
            "--control-points".as_ref(),
            "60".as_ref(),
        ]);
        serde_json::from_slice(&stdout).unwrap()
    };
    let (hyphen, wire) = (run("lap-time"), run("lap_time"));
    assert_eq!(hyphen["solver"]["objective"], "lap_time");
    assert_eq!(hyphen["metrics"], wire["metrics"]);
    let (_, err) = run_fails(["optimize", "--objective", "fastest"], 2);
    assert!(
        err.contains("curvature") && err.contains("lap_time"),
        "{err}"
    );
}

#[test]
fn sweep_writes_one_row_per_variant_in_grid_order_with_the_metrics_optimize_gives() {
    let args = [
        "sweep",
        "--vary",
        "v_max_mps=50,60",
        "--vary",
        "accel_mps2=8:10:1",
    ];
    let table = String::from_utf8(run_ok(&args.map(std::ffi::OsStr::new))).unwrap();
    let mut rows = table.lines();
    let header: Vec<&str> = rows.next().unwrap().split(',').collect();
    // the axes in the vehicle's field order (accel before v_max), then the metrics
    assert_eq!(header[..3], ["index", "accel_mps2", "v_max_mps"]);
    assert_eq!(header[header.len() - 2..], ["error_code", "error"]);
    let lap = header.iter().position(|h| *h == "lap_time_s").unwrap();
    let rows: Vec<Vec<String>> = rows
        .map(|r| r.split(',').map(str::to_string).collect())
        .collect();
    let order: Vec<(&str, &str)> = rows.iter().map(|r| (&*r[1], &*r[2])).collect();
    assert_eq!(
        order,
        [
            ("8.0", "50.0"),
            ("8.0", "60.0"),
            ("9.0", "50.0"),
            ("9.0", "60.0"),
            ("10.0", "50.0"),
            ("10.0", "60.0")
        ]
    );
    for r in &rows {
        let doc = run_ok(
            &[
                "optimize",
                "--json",
                "--accel-mps2",
                &r[1],
                "--v-max-mps",
                &r[2],
            ]
            .map(std::ffi::OsStr::new),
        );
        let doc: serde_json::Value = serde_json::from_slice(&doc).unwrap();
        assert_eq!(r[lap], doc["metrics"]["lap_time_s"].to_string(), "{r:?}");
        assert_eq!(r.last().map(String::as_str), Some(""));
    }
    let (_, err) = run_fails(["sweep", "--vary", "accel_mps2=1:0:1"], 2);
    assert!(err.contains("vary.accel_mps2"));
}

/// A sweep over widths (a line stage a width, computed on every core) gives each width the
/// line `optimize` gives it, in the grid's order.
#[test]
fn a_sweep_over_widths_gives_each_width_the_line_optimize_gives() {
    let widths = ["1.6", "1.8", "2.0", "2.2", "2.4"];
    let table = String::from_utf8(run_ok(
        &[
            "sweep",
            "--vary",
            &format!("vehicle_width_m={}", widths.join(",")),
        ]
        .map(std::ffi::OsStr::new),
    ))
    .unwrap();
    let mut rows = table.lines();
    let header: Vec<&str> = rows.next().unwrap().split(',').collect();
    let column = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let (lap, kappa) = (column("lap_time_s"), column("kappa_sq_integral"));
    let rows: Vec<Vec<&str>> = rows.map(|r| r.split(',').collect()).collect();
    assert_eq!(rows.len(), widths.len(), "{table}");
    for (row, width) in rows.iter().zip(widths) {
        let doc =
            run_ok(&["optimize", "--json", "--vehicle-width-m", width].map(std::ffi::OsStr::new));
        let doc: serde_json::Value = serde_json::from_slice(&doc).unwrap();
        let metrics = &doc["metrics"];
        assert_eq!(row[1].parse::<f64>().ok(), width.parse().ok(), "{row:?}");
        assert_eq!(row[lap], metrics["lap_time_s"].to_string(), "{row:?}");
        assert_eq!(
            row[kappa],
            metrics["kappa_sq_integral"].to_string(),
            "{row:?}"
        );
    }
}

/// A later variant with no line (a car wider than the demo circuit) is an error in its own
/// row, with REST's code and `optimize`'s message, and the rows after it are computed, as on
/// the service; the first variant's error is the run's. The sweep once failed whole at any
/// group's line, and its rows once carried the message alone.
#[test]
fn a_sweep_writes_a_later_variants_line_error_in_its_row_and_goes_on() {
    let table = String::from_utf8(run_ok(
        &[
            "sweep",
            "--vary",
            "accel_mps2=8,10",
            "--vary",
            "vehicle_width_m=2,99",
        ]
        .map(std::ffi::OsStr::new),
    ))
    .unwrap();
    let rows: Vec<&str> = table.lines().skip(1).collect();
    assert_eq!(rows.len(), 4, "{table}");
    let (_, wide) = run_fails(["optimize", "--vehicle-width-m", "99"], 1);
    let message = wide.trim().trim_start_matches("error: ");
    for (r, row) in rows.iter().enumerate() {
        if r % 2 == 1 {
            assert!(
                row.ends_with(&format!(",infeasible,\"{message}\"")),
                "{row}"
            );
        } else {
            assert!(row.ends_with(",,"), "{row}");
        }
    }
    let (stdout, err) = run_fails(["sweep", "--vary", "vehicle_width_m=99,2"], 1);
    assert!(stdout.is_empty());
    assert!(err.contains(message));
}

/// A lap-time sweep leaves out a further start as `optimize` does, instead of failing: on the
/// demo at a 3 m step, 400 control points pass the stations check and the start at 480 does
/// not. The sweep once computed every start's curvature line first and stopped at that
/// start's error.
#[test]
fn a_lap_time_sweep_leaves_out_a_refused_further_start_as_optimize_does() {
    let options = [
        "--objective",
        "lap_time",
        "--step-m",
        "3",
        "--control-points",
        "400",
        "--lap-time-iterations",
        "2",
        "--lap-time-refine-iterations",
        "0",
    ];
    let sweep = [&["sweep", "--vary", "accel_mps2=8,10"][..], &options].concat();
    fn os<'a>(args: &[&'a str]) -> Vec<&'a std::ffi::OsStr> {
        args.iter().map(|a| std::ffi::OsStr::new(*a)).collect()
    }
    let table = String::from_utf8(run_ok(&os(&sweep))).unwrap();
    let mut rows = table.lines();
    let header: Vec<&str> = rows.next().unwrap().split(',').collect();
    let lap = header.iter().position(|h| *h == "lap_time_s").unwrap();
    let rows: Vec<Vec<&str>> = rows.map(|r| r.split(',').collect()).collect();
    assert_eq!(rows.len(), 2);
    for r in &rows {
        let one = [&["optimize", "--json", "--accel-mps2", r[1]][..], &options].concat();
        let doc: serde_json::Value = serde_json::from_slice(&run_ok(&os(&one))).unwrap();
        let left = &doc["solver"]["lap_time_starts_left_out"];
        assert_eq!(left[0]["control_points"], 480, "{left}");
        assert_eq!(r[lap], doc["metrics"]["lap_time_s"].to_string(), "{r:?}");
        assert_eq!(r.last(), Some(&""));
    }
}

/// The README's sample of `raceline optimize ../shared/tracks/Monza.csv` is what the command
/// prints (timings aside): a change to the results has to update it (it had fallen two
/// algorithm versions behind before this test).
#[test]
fn the_readmes_monza_table_is_what_optimize_prints() {
    let Some(dir) = super::fixtures::tracks_dir() else {
        return;
    };
    let readme = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/README.md"))
        .expect("README.md");
    let start = readme
        .find("metric                       optimized")
        .expect("the README shows optimize's table");
    let end = start + readme[start..].find("```").expect("the table's block ends");
    let shown: Vec<&str> = readme[start..end].lines().collect();
    let stdout = run_ok(&["optimize".as_ref(), dir.join("Monza.csv").as_os_str()]);
    let text = String::from_utf8(stdout).unwrap();
    let printed: Vec<&str> = text.lines().filter(|l| !l.starts_with("timings")).collect();
    assert_eq!(
        shown.iter().map(|l| l.trim_end()).collect::<Vec<_>>(),
        printed
            .iter()
            .map(|l| l.trim_end())
            .take(shown.len())
            .collect::<Vec<_>>(),
        "the README's Monza table (update it from `raceline optimize ../shared/tracks/Monza.csv`)"
    );
    assert_eq!(
        shown.len(),
        printed.len(),
        "the README shows every line but the timings"
    );
}
