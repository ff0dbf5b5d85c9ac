//! Solving a step QP: first by the [`banded`] interior-point method, which uses
//! the QP's shape, and by Clarabel whenever that one hands a QP on (breakdown, no
//! convergence, infeasible rows). This is the only user of Clarabel. Two-sided and one-sided
//! rows arrive as `A x ≤ b`, which is Clarabel's `A x + s = b, s ∈ R₊^m`. P goes in as its
//! upper triangle (a lower-only P silently solves a different problem).

use std::time::{Duration, Instant};

use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, SolverStatus, SupportedConeT};

use super::banded;
use super::formulate::{Qp, UpperCsc};

/// What came of a solve, read from the solver's status every time.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum QpStatus {
    /// Solved (possibly to reduced accuracy).
    Solved,
    /// The track-limit rows cannot all hold.
    Infeasible,
    /// The time limit fired.
    TimeLimit,
    /// Anything else: numerical trouble, iteration limit.
    Failed,
}

/// A solve's outcome.
#[derive(Debug, Clone)]
pub struct QpOutcome {
    /// The status.
    pub status: QpStatus,
    /// Clarabel's own status, for reports.
    pub raw_status: String,
    /// The step (meaningful when solved).
    pub x: Vec<f64>,
    /// Interior-point iterations.
    pub iterations: u32,
    /// Dual values of the rows (positive where a row is active).
    pub z: Vec<f64>,
    /// Which method produced it.
    pub method: QpMethod,
}

/// The method that solved a QP.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum QpMethod {
    /// The banded interior-point method ([`banded`]).
    Banded,
    /// Clarabel, after the banded method handed the QP on.
    Clarabel,
}

/// The constraint matrix in CSC from its sparse rows: a counting sort by column. Rows are
/// visited in order, so each column comes out sorted; a row never repeats a column (each
/// coefficient is one variable of one control point).
fn csc_from_rows(rows: &[Vec<(usize, f64)>], n: usize) -> CscMatrix<f64> {
    let mut colptr = vec![0usize; n + 1];
    for row in rows {
        for &(j, _) in row {
            colptr[j + 1] += 1;
        }
    }
    for j in 0..n {
        colptr[j + 1] += colptr[j];
    }
    let total = colptr[n];
    let mut next = colptr.clone();
    let (mut rowval, mut nzval) = (vec![0usize; total], vec![0.0f64; total]);
    for (r, row) in rows.iter().enumerate() {
        for &(j, v) in row {
            rowval[next[j]] = r;
            nzval[next[j]] = v;
            next[j] += 1;
        }
    }
    CscMatrix::new(rows.len(), n, colptr, rowval, nzval)
}

/// How accurately a QP is solved.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Accuracy {
    /// Clarabel's tolerances (duality gap and feasibility to 1e-8).
    Full,
    /// Duality gap and feasibility to [`COARSE_TOL`]: for a step that is only a start.
    Coarse,
}

/// Relative tolerance of an [`Accuracy::Coarse`] solve.
pub const COARSE_TOL: f64 = 1e-3;

/// Solve `qp` to full accuracy within `time_limit_s` seconds (infinite when `None`).
pub fn solve(qp: &Qp, time_limit_s: Option<f64>) -> QpOutcome {
    solve_to(qp, time_limit_s, Accuracy::Full)
}

/// Solve `qp` to `accuracy` within `time_limit_s` seconds (infinite when `None`): by the
/// banded method, and by Clarabel in the time left when that one hands the QP on.
pub fn solve_to(qp: &Qp, time_limit_s: Option<f64>, accuracy: Accuracy) -> QpOutcome {
    let deadline = deadline_after(time_limit_s);
    match banded::solve(qp, deadline, accuracy) {
        Ok(out) => out,
        Err(_) => clarabel_until(qp, deadline, accuracy),
    }
}

/// The instant `time_limit_s` seconds from now (none when `None`, or too far to represent).
fn deadline_after(time_limit_s: Option<f64>) -> Option<Instant> {
    time_limit_s
        .and_then(|t| Duration::try_from_secs_f64(t.max(0.0)).ok())
        .and_then(|d| Instant::now().checked_add(d))
}

/// The most variables for which Clarabel takes a QP's low-rank part ([`Qp::low_rank`], a
/// lap-time step's quasi-Newton correction) added to P, which makes P dense: n² entries,
/// and a factorisation of cubic cost in Clarabel's set-up, where its time limit is not
/// checked. A lap-time step of 10 000 variables (5 000 control points, `free_xy`, a 0.1 m
/// step on Catalunya) that the banded method handed on held a worker and 4.8 GB for about
/// two minutes against a 3 s deadline. Beyond this count Clarabel solves the QP with P
/// alone, the step's metric without its correction (as at a lap-time run's first step):
/// the loop accepts a step on the lap time the QSS gives, not on the model. At this count
/// the dense P is 8 MB.
pub const DENSE_LOW_RANK_MAX_VARS: usize = 1000;

/// Solve `qp` by Clarabel alone; beyond [`DENSE_LOW_RANK_MAX_VARS`] variables without its
/// low-rank part (`raw_status` then says so).
pub fn clarabel(qp: &Qp, time_limit_s: Option<f64>, accuracy: Accuracy) -> QpOutcome {
    clarabel_until(qp, deadline_after(time_limit_s), accuracy)
}

/// [`clarabel`] until `deadline`: its set-up (P and A assembled, the KKT ordering and
/// factorisation) and a retry with refinement spend the same time, not a fresh limit each.
fn clarabel_until(qp: &Qp, deadline: Option<Instant>, accuracy: Accuracy) -> QpOutcome {
    let n = qp.n;
    // P as the QP has it (its low-rank part, if any, added densely), or P alone
    let whole = qp.low_rank.is_empty() || n <= DENSE_LOW_RANK_MAX_VARS;
    let UpperCsc {
        colptr,
        rowval,
        nzval,
    } = if whole {
        qp.p_with_low_rank()
    } else {
        qp.p.clone()
    };
    let p = CscMatrix::new(n, n, colptr, rowval, nzval);
    let m = qp.a.len();
    let a = csc_from_rows(&qp.a, n);
    let cones = if m > 0 {
        vec![SupportedConeT::NonnegativeConeT(m)]
    } else {
        vec![]
    };
    let mut out = solve_with(qp, &p, &a, &cones, deadline, accuracy, false);
    if out.status == QpStatus::Failed {
        // numerical trouble: once more with iterative refinement of the KKT solves
        out = solve_with(qp, &p, &a, &cones, deadline, accuracy, true);
    }
    if !whole {
        out.raw_status = format!(
            "{} (P without its low-rank part: {n} variables, over {DENSE_LOW_RANK_MAX_VARS})",
            out.raw_status
        );
    }
    out
}

/// One Clarabel solve. Iterative refinement is off by default: the objective is scaled to a
/// unit diagonal and the rows have O(1) coefficients, and refinement cost a fifth of the
/// pipeline's instructions on Monza for identical solutions (measured with callgrind).
fn solve_with(
    qp: &Qp,
    p: &CscMatrix<f64>,
    a: &CscMatrix<f64>,
    cones: &[SupportedConeT<f64>],
    deadline: Option<Instant>,
    accuracy: Accuracy,
    refine: bool,
) -> QpOutcome {
    let (n, m) = (qp.n, qp.a.len());
    let unsolved = |raw_status: String| QpOutcome {
        status: QpStatus::Failed,
        raw_status,
        x: vec![0.0; n],
        iterations: 0,
        z: vec![0.0; m],
        method: QpMethod::Clarabel,
    };
    let mut settings = DefaultSettings::<f64> {
        verbose: false,
        time_limit: f64::INFINITY,
        presolve_enable: false,
        iterative_refinement_enable: refine,
        // one Ruiz pass: the objective comes scaled to a unit mean diagonal and the rows
        // have O(1) coefficients, so further passes (the default is 10) only cost time
        // (measured over the 20 circuits: the same 153 QPs, the same lines within 0.003%,
        // 6% fewer instructions)
        equilibrate_max_iter: 1,
        ..DefaultSettings::default()
    };
    if accuracy == Accuracy::Coarse {
        settings.tol_gap_abs = COARSE_TOL;
        settings.tol_gap_rel = COARSE_TOL;
        settings.tol_feas = COARSE_TOL;
        settings.tol_ktratio = COARSE_TOL;
    }
    let mut solver = match DefaultSolver::new(p, &qp.q, a, &qp.b, cones, settings.clone()) {
        Ok(s) => s,
        Err(e) => return unsolved(format!("setup error: {e}")),
    };
    // Clarabel's limit counts its iterations only: it gets the seconds left once set up
    if let Some(d) = deadline {
        let left = d.saturating_duration_since(Instant::now()).as_secs_f64();
        if left <= 0.0 {
            return QpOutcome {
                status: QpStatus::TimeLimit,
                ..unsolved("the time limit passed in Clarabel's set-up".into())
            };
        }
        settings.time_limit = left;
        if let Err(e) = solver.update_settings(settings) {
            return unsolved(format!("settings error: {e}"));
        }
    }
    solver.solve();
    let sol = &solver.solution;
    let status = match sol.status {
        SolverStatus::Solved | SolverStatus::AlmostSolved => QpStatus::Solved,
        SolverStatus::PrimalInfeasible | SolverStatus::AlmostPrimalInfeasible => {
            QpStatus::Infeasible
        }
        SolverStatus::MaxTime => QpStatus::TimeLimit,
        SolverStatus::Unsolved
        | SolverStatus::DualInfeasible
        | SolverStatus::AlmostDualInfeasible
        | SolverStatus::MaxIterations
        | SolverStatus::NumericalError
        | SolverStatus::InsufficientProgress
        | SolverStatus::CallbackTerminated => QpStatus::Failed,
    };
    QpOutcome {
        status,
        raw_status: format!("{:?}", sol.status),
        x: sol.x.clone(),
        iterations: sol.iterations,
        z: sol.z.clone(),
        method: QpMethod::Clarabel,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `min x0² + x0 x1 + x1² − 2 x0 − 4 x1` (unconstrained optimum (0, 2)) subject to rows.
    fn small_qp(a: Vec<Vec<(usize, f64)>>, b: Vec<f64>) -> Qp {
        Qp {
            n: 2,
            p: UpperCsc {
                colptr: vec![0, 1, 3],
                rowval: vec![0, 0, 1],
                nzval: vec![2.0, 1.0, 2.0],
            },
            q: vec![-2.0, -4.0],
            a,
            b,
            low_rank: Vec::new(),
        }
    }

    #[test]
    fn solves_a_small_box_qp_from_an_upper_triangle() {
        // with x0 ≥ 0.5
        let qp = small_qp(vec![vec![(0, -1.0)]], vec![-0.5]);
        let out = solve(&qp, None);
        assert_eq!(out.status, QpStatus::Solved);
        // x0 = 0.5 active; 2 x1 + x0 − 4 = 0 → x1 = 1.75
        assert!(
            (out.x[0] - 0.5).abs() < 1e-6 && (out.x[1] - 1.75).abs() < 1e-6,
            "{:?}",
            out.x
        );
    }

    #[test]
    fn a_coarse_solve_is_close_and_takes_fewer_iterations() {
        // with x0 ≥ 0.5 and x0 + x1 ≤ 2
        let qp = small_qp(
            vec![vec![(0, -1.0)], vec![(0, 1.0), (1, 1.0)]],
            vec![-0.5, 2.0],
        );
        let (full, coarse) = (solve(&qp, None), solve_to(&qp, None, Accuracy::Coarse));
        assert_eq!(coarse.status, QpStatus::Solved);
        assert!(
            coarse.iterations < full.iterations,
            "{} vs {}",
            coarse.iterations,
            full.iterations
        );
        for (a, b) in coarse.x.iter().zip(&full.x) {
            assert!((a - b).abs() < 1e-2, "{:?} vs {:?}", coarse.x, full.x);
        }
    }

    /// A diagonal QP of `n` variables, `min ½ Σ x_i² − Σ x_i` subject to `x_i ≤ 0.8`, with a
    /// low-rank part `(1, u)` of `u` all ones scaled by 0.1.
    fn low_rank_box_qp(n: usize) -> Qp {
        Qp {
            n,
            p: UpperCsc {
                colptr: (0..=n).collect(),
                rowval: (0..n).collect(),
                nzval: vec![1.0; n],
            },
            q: vec![-1.0; n],
            a: (0..n).map(|i| vec![(i, 1.0)]).collect(),
            b: vec![0.8; n],
            low_rank: vec![(1.0, vec![0.1; n])],
        }
    }

    #[test]
    fn clarabel_takes_the_low_rank_part_densely_only_up_to_its_bound() {
        let solved = |qp: &Qp| {
            let out = clarabel(qp, None, Accuracy::Full);
            assert_eq!(out.status, QpStatus::Solved, "{}", out.raw_status);
            out
        };
        for (n, dense) in [
            (DENSE_LOW_RANK_MAX_VARS, true),
            (DENSE_LOW_RANK_MAX_VARS + 1, false),
        ] {
            let qp = low_rank_box_qp(n);
            let without = Qp {
                low_rank: Vec::new(),
                ..qp.clone()
            };
            let (with_part, alone) = (solved(&qp), solved(&without));
            // P alone: x = 1 capped at 0.8; with the part, x_i + 0.01 Σ x = 1 pulls x below
            assert!(alone.x.iter().all(|x| (x - 0.8).abs() < 1e-6));
            let same = with_part.x == alone.x;
            assert_eq!(same, !dense, "{n} variables: {:?}", &with_part.x[..2]);
            assert_eq!(with_part.raw_status.contains("low-rank part"), !dense);
        }
    }

    /// Clarabel's own limit counts its iterations only: a deadline that passes while it sets
    /// up (a large lap-time step's dense P is factorised there) ends the QP before its first
    /// iteration, and a deadline still ahead is handed to it as the seconds then left.
    #[test]
    fn a_deadline_that_passes_in_clarabels_set_up_ends_the_qp_before_it_iterates() {
        let qp = low_rank_box_qp(4);
        let out = clarabel_until(&qp, Some(Instant::now()), Accuracy::Full);
        assert_eq!(out.status, QpStatus::TimeLimit);
        assert_eq!(out.iterations, 0);
        assert!(out.raw_status.contains("set-up"), "{}", out.raw_status);
        let ahead = Instant::now() + Duration::from_secs(600);
        let out = clarabel_until(&qp, Some(ahead), Accuracy::Full);
        assert_eq!(out.status, QpStatus::Solved, "{}", out.raw_status);
        assert!(out.iterations > 0);
    }

    /// The banded method cannot certify infeasible rows: it hands them to Clarabel, which
    /// reports them.
    #[test]
    fn infeasible_rows_are_handed_on_and_reported_by_clarabel() {
        let qp = Qp {
            n: 1,
            p: UpperCsc {
                colptr: vec![0, 1],
                rowval: vec![0],
                nzval: vec![1.0],
            },
            q: vec![0.0],
            a: vec![vec![(0, 1.0)], vec![(0, -1.0)]],
            b: vec![-1.0, -1.0], // x ≤ −1 and x ≥ 1
            low_rank: Vec::new(),
        };
        assert!(banded::solve(&qp, None, Accuracy::Full).is_err());
        let out = solve(&qp, None);
        assert_eq!(out.status, QpStatus::Infeasible);
        assert_eq!(out.method, QpMethod::Clarabel);
    }
}
