//! The standard Prometheus process series (`process_resident_memory_bytes` and its kin,
//! as Prometheus' own client libraries name them), sampled from `/proc` at each scrape of
//! `GET /metrics`. The `raceline_*` gauges count what the service charges to its budgets;
//! these count what the process holds, so an operator sees both against the container's
//! memory and file-descriptor limits. Off Linux (no `/proc`), no sample is written.

use std::fmt::Write;

/// Clock ticks per second of `/proc`'s CPU times: the kernel's `USER_HZ`, 100 on every
/// architecture Linux builds for by default (Prometheus' `procfs` assumes the same).
const USER_HZ: f64 = 100.0;

/// One sample of the process: each value `None` where `/proc` did not give it.
#[derive(Debug, Clone, Default, PartialEq)]
pub(crate) struct Sample {
    /// User and system CPU time, s.
    cpu_seconds: Option<f64>,
    /// Resident set, bytes.
    resident_bytes: Option<f64>,
    /// Virtual memory, bytes.
    virtual_bytes: Option<f64>,
    /// Open file descriptors.
    open_fds: Option<f64>,
    /// The soft limit of open file descriptors.
    max_fds: Option<f64>,
    /// OS threads.
    threads: Option<f64>,
    /// Start of the process, s since the Unix epoch.
    start_time_seconds: Option<f64>,
}

/// One series of the exposition.
struct Series {
    name: &'static str,
    /// Its Prometheus type.
    kind: &'static str,
    help: &'static str,
    /// Its value in a sample.
    value: fn(&Sample) -> Option<f64>,
}

/// The one list the exposition is written from.
const SERIES: [Series; 7] = [
    Series {
        name: "process_cpu_seconds_total",
        kind: "counter",
        help: "Total user and system CPU time spent in seconds.",
        value: |s| s.cpu_seconds,
    },
    Series {
        name: "process_resident_memory_bytes",
        kind: "gauge",
        help: "Resident memory size in bytes.",
        value: |s| s.resident_bytes,
    },
    Series {
        name: "process_virtual_memory_bytes",
        kind: "gauge",
        help: "Virtual memory size in bytes.",
        value: |s| s.virtual_bytes,
    },
    Series {
        name: "process_open_fds",
        kind: "gauge",
        help: "Number of open file descriptors.",
        value: |s| s.open_fds,
    },
    Series {
        name: "process_max_fds",
        kind: "gauge",
        help: "Maximum number of open file descriptors.",
        value: |s| s.max_fds,
    },
    Series {
        name: "process_threads",
        kind: "gauge",
        help: "Number of OS threads in the process.",
        value: |s| s.threads,
    },
    Series {
        name: "process_start_time_seconds",
        kind: "gauge",
        help: "Start time of the process since unix epoch in seconds.",
        value: |s| s.start_time_seconds,
    },
];

impl Sample {
    /// The process now, from `/proc/self` (every value `None` where it cannot be read).
    pub(crate) fn now() -> Sample {
        let read = |path: &str| std::fs::read_to_string(path).ok();
        let stat = read("/proc/self/stat").and_then(|t| Stat::parse(&t));
        let status = read("/proc/self/status").unwrap_or_default();
        let boot_s = read("/proc/stat").and_then(|t| number_after(&t, "btime "));
        Sample {
            cpu_seconds: stat.map(|s| (s.utime + s.stime) as f64 / USER_HZ),
            resident_bytes: number_after(&status, "VmRSS:").map(|k| k * 1024.0),
            virtual_bytes: number_after(&status, "VmSize:").map(|k| k * 1024.0),
            open_fds: std::fs::read_dir("/proc/self/fd")
                .ok()
                .map(|d| d.count() as f64),
            max_fds: read("/proc/self/limits").and_then(|t| number_after(&t, "Max open files")),
            threads: number_after(&status, "Threads:"),
            start_time_seconds: stat
                .zip(boot_s)
                .map(|(s, boot)| boot + s.start_ticks as f64 / USER_HZ),
        }
    }

    /// Append the Prometheus text exposition of the values present.
    pub(crate) fn render_into(&self, out: &mut String) {
        for Series {
            name,
            kind,
            help,
            value,
        } in SERIES
        {
            if let Some(v) = value(self) {
                let _ = write!(
                    out,
                    "# HELP {name} {help}\n# TYPE {name} {kind}\n{name} {v}\n"
                );
            }
        }
    }
}

/// The fields of `/proc/self/stat` the series need.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Stat {
    utime: u64,
    stime: u64,
    start_ticks: u64,
}

impl Stat {
    /// Parse `pid (comm) state …`: `comm` may hold spaces and parentheses, so the fields
    /// are counted from the last `)`. utime, stime and starttime are fields 14, 15 and 22.
    fn parse(text: &str) -> Option<Stat> {
        let after = &text[text.rfind(')')? + 1..];
        // the first field after `comm` is field 3 (the state)
        let field = |n: usize| after.split_whitespace().nth(n - 3)?.parse().ok();
        Some(Stat {
            utime: field(14)?,
            stime: field(15)?,
            start_ticks: field(22)?,
        })
    }
}

/// The first number after `key` on the line that starts with it: `VmRSS:  1234 kB` (kB)
/// and `Threads:` in `/proc/self/status`, `btime` in `/proc/stat` (s since the Unix epoch),
/// `Max open files` in `/proc/self/limits` (its soft limit; `None` when unlimited).
fn number_after(text: &str, key: &str) -> Option<f64> {
    text.lines()
        .find_map(|l| l.strip_prefix(key))?
        .split_whitespace()
        .next()?
        .parse()
        .ok()
}

/// The process's soft limit of open files before and after [`raise_open_files_limit`]
/// (`None`: no limit, or not known).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct OpenFiles {
    pub(crate) before: Option<u64>,
    pub(crate) after: Option<u64>,
}

/// Raise the soft limit of open files to `needed`, or to the hard limit where that is lower;
/// a limit already at or above `needed` is left as it is (as Go's runtime and NGINX's
/// `worker_rlimit_nofile` do, so that the limit the service's caps assume is the one it has).
/// Off Unix, nothing is read or changed.
pub(crate) fn raise_open_files_limit(needed: u64) -> OpenFiles {
    #[cfg(unix)]
    {
        use rustix::process::{getrlimit, setrlimit, Resource, Rlimit};
        let limit = getrlimit(Resource::Nofile);
        let before = limit.current;
        let target = match (before, limit.maximum) {
            (Some(soft), _) if soft >= needed => None,
            (Some(_), Some(hard)) => Some(needed.min(hard)),
            (Some(_), None) => Some(needed),
            (None, _) => None,
        };
        let after = match target {
            Some(target)
                if setrlimit(
                    Resource::Nofile,
                    Rlimit {
                        current: Some(target),
                        maximum: limit.maximum,
                    },
                )
                .is_ok() =>
            {
                Some(target)
            }
            _ => before,
        };
        OpenFiles { before, after }
    }
    #[cfg(not(unix))]
    {
        let _ = needed;
        OpenFiles {
            before: None,
            after: None,
        }
    }
}

/// The memory limit of the process, bytes: the smallest of cgroup v2's `memory.max` and
/// cgroup v1's `memory.limit_in_bytes` over its own cgroup and each ancestor
/// ([`limit_files`]). `None` without a cgroup file or without a limit.
pub(crate) fn container_memory_limit_bytes() -> Option<u64> {
    let own = std::fs::read_to_string("/proc/self/cgroup").unwrap_or_default();
    limit_files(&own)
        .iter()
        .filter_map(|file| std::fs::read_to_string(file).ok())
        .filter_map(|text| memory_limit(&text))
        .min()
}

/// The memory limit files that may bound the process, from `/proc/self/cgroup` (`own`):
/// those of the root of `/sys/fs/cgroup` (where a container sees its own cgroup), then of
/// its cgroup and each ancestor, v2 (`0::/path`) and v1 (`N:…memory…:/path`).
fn limit_files(own: &str) -> Vec<String> {
    let mut files = vec![
        "/sys/fs/cgroup/memory.max".to_string(),
        "/sys/fs/cgroup/memory/memory.limit_in_bytes".to_string(),
    ];
    for line in own.lines() {
        let mut fields = line.splitn(3, ':');
        let (Some(_), Some(controllers), Some(path)) =
            (fields.next(), fields.next(), fields.next())
        else {
            continue;
        };
        let (root, file) = if controllers.is_empty() {
            ("/sys/fs/cgroup", "memory.max")
        } else if controllers.split(',').any(|c| c == "memory") {
            ("/sys/fs/cgroup/memory", "memory.limit_in_bytes")
        } else {
            continue;
        };
        let mut dir = path.trim_end_matches('/');
        while !dir.is_empty() {
            files.push(format!("{root}{dir}/{file}"));
            dir = &dir[..dir.rfind('/').unwrap_or(0)];
        }
    }
    files
}

/// A cgroup memory limit file's value: `max` (v2) or a page-rounded `i64::MAX` (v1) is no
/// limit.
fn memory_limit(text: &str) -> Option<u64> {
    let bytes: u64 = text.trim().parse().ok()?;
    (bytes < 1 << 62).then_some(bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_stat_fields_are_counted_from_the_last_parenthesis_of_the_command_name() {
        // a command name with a space and a `)` of its own, as a thread can be named
        let text = "4242 (web (x) 1) S 1 4242 4242 0 -1 4194560 1 0 0 0 \
                    250 75 0 0 20 0 9 0 783555 2998272 364 18446744073709551615\n";
        assert_eq!(
            Stat::parse(text),
            Some(Stat {
                utime: 250,
                stime: 75,
                start_ticks: 783555,
            })
        );
        assert_eq!(Stat::parse("4242 (cut short) S 1 2"), None);
    }

    #[test]
    fn status_limits_and_boot_time_lines_give_their_numbers() {
        let status = "Name:\traceline\nVmSize:\t  204800 kB\nVmRSS:\t   10240 kB\nThreads:\t7\n";
        assert_eq!(number_after(status, "VmRSS:"), Some(10240.0));
        assert_eq!(number_after(status, "VmSize:"), Some(204800.0));
        assert_eq!(number_after(status, "Threads:"), Some(7.0));
        assert_eq!(number_after(status, "VmSwap:"), None);
        let limits = "Limit                     Soft Limit           Hard Limit           Units\n\
                      Max open files            1024                 524288               files\n";
        assert_eq!(number_after(limits, "Max open files"), Some(1024.0));
        let unlimited =
            "Max open files            unlimited            unlimited            files\n";
        assert_eq!(number_after(unlimited, "Max open files"), None);
        assert_eq!(
            number_after("cpu  1 2 3\nbtime 1798114530\n", "btime "),
            Some(1798114530.0)
        );
    }

    #[test]
    fn a_cgroup_memory_file_gives_its_limit_and_no_limit_for_max() {
        assert_eq!(memory_limit("1073741824\n"), Some(1 << 30));
        assert_eq!(memory_limit("max\n"), None, "cgroup v2 without a limit");
        assert_eq!(
            memory_limit("9223372036854771712\n"),
            None,
            "cgroup v1 without a limit"
        );
        assert_eq!(memory_limit(""), None);
    }

    #[test]
    fn the_limit_files_are_the_roots_then_each_cgroup_of_the_process_up_to_the_top() {
        let own = "12:cpu,cpuacct:/pod\n4:memory:/kubepods/pod1/\n0::/user.slice/app\n";
        assert_eq!(
            limit_files(own),
            [
                "/sys/fs/cgroup/memory.max",
                "/sys/fs/cgroup/memory/memory.limit_in_bytes",
                "/sys/fs/cgroup/memory/kubepods/pod1/memory.limit_in_bytes",
                "/sys/fs/cgroup/memory/kubepods/memory.limit_in_bytes",
                "/sys/fs/cgroup/user.slice/app/memory.max",
                "/sys/fs/cgroup/user.slice/memory.max",
            ]
        );
        // a container's own cgroup is the root: nothing more to walk
        assert_eq!(limit_files("0::/\n").len(), 2);
    }

    #[test]
    fn only_the_values_present_are_written_each_with_its_help_and_type() {
        let sample = Sample {
            resident_bytes: Some(10_485_760.0),
            open_fds: Some(12.0),
            ..Sample::default()
        };
        let mut out = String::new();
        sample.render_into(&mut out);
        assert_eq!(
            out,
            "# HELP process_resident_memory_bytes Resident memory size in bytes.\n\
             # TYPE process_resident_memory_bytes gauge\n\
             process_resident_memory_bytes 10485760\n\
             # HELP process_open_fds Number of open file descriptors.\n\
             # TYPE process_open_fds gauge\n\
             process_open_fds 12\n"
        );
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn on_linux_every_series_is_sampled_from_proc() {
        let s = Sample::now();
        for Series { name, value, .. } in SERIES {
            assert!(value(&s).is_some_and(f64::is_finite), "{name}: {s:?}");
        }
        assert!(
            s.resident_bytes.unwrap() > 0.0 && s.threads.unwrap() >= 1.0,
            "{s:?}"
        );
    }
}
