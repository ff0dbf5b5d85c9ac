//! A `raceline serve` binary started by a measurement example: both listeners on
//! `127.0.0.1:0`, JSON logs, and their addresses read from its startup line.

use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::process::{Child, Command, Stdio};

#[path = "loopback.rs"]
mod loopback;

/// The served process and its listen addresses; killed when dropped.
pub struct Served {
    pub child: Child,
    pub http: SocketAddr,
    pub grpc: SocketAddr,
}

impl Served {
    /// Start `binary serve` on 127.0.0.1:0 for both listeners with JSON logs and `args`
    /// after, and wait for its "raceline serving" line; its later lines are read and dropped.
    pub fn start(binary: &str, args: &[&str]) -> Served {
        let mut child = Command::new(binary)
            .args(loopback::SERVE_ON_LOOPBACK)
            .args(args)
            .stdout(Stdio::piped())
            .spawn()
            .unwrap_or_else(|e| panic!("{binary}: {e}"));
        let mut lines = BufReader::new(child.stdout.take().expect("piped")).lines();
        let fields = loop {
            let line = lines
                .next()
                .expect("the server exited")
                .expect("a log line");
            let Ok(log) = serde_json::from_str::<serde_json::Value>(&line) else {
                continue;
            };
            if log["fields"]["message"] == "raceline serving" {
                break log["fields"].clone();
            }
        };
        std::thread::spawn(move || lines.for_each(drop));
        let addr = |name: &str| fields[name].as_str().expect(name).parse().expect(name);
        Served {
            http: addr("http"),
            grpc: addr("grpc"),
            child,
        }
    }
}

impl Drop for Served {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
