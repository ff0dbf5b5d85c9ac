//! `raceline-healthcheck`: the container's HEALTHCHECK probe. Sends `GET /healthz` to the
//! port of `RACELINE_HTTP` (the address `raceline serve` reads, with its default) on
//! 127.0.0.1 and exits 0 on a 200, 1 otherwise. Std only, so the runtime image needs no
//! shell, curl or wget.

use std::io::{Read, Write};
use std::net::TcpStream;
use std::process::ExitCode;
use std::time::Duration;

use raceline::server::ServeConfig;

fn main() -> ExitCode {
    let addr =
        std::env::var(ServeConfig::ENV_HTTP).unwrap_or_else(|_| ServeConfig::DEFAULT_HTTP.into());
    let port = addr.rsplit(':').next().unwrap_or_default();
    let target = format!("127.0.0.1:{port}");
    let probe = || -> std::io::Result<bool> {
        let mut stream = TcpStream::connect(&target)?;
        stream.set_read_timeout(Some(Duration::from_secs(3)))?;
        stream
            .write_all(b"GET /healthz HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n")?;
        let mut head = [0u8; 12];
        stream.read_exact(&mut head)?;
        Ok(head.starts_with(b"HTTP/1.1 200"))
    };
    match probe() {
        Ok(true) => ExitCode::SUCCESS,
        Ok(false) => {
            eprintln!("raceline-healthcheck: {target}/healthz did not answer 200");
            ExitCode::FAILURE
        }
        Err(e) => {
            eprintln!("raceline-healthcheck: {target}: {e}");
            ExitCode::FAILURE
        }
    }
}
