//! The measurement examples' probes of a served binary: `/healthz` and gRPC health, each on
//! a fresh connection and bounded in time, answering what they got as text.

use std::net::SocketAddr;
use std::time::Duration;

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

/// How long a probe may take before it counts as unanswered.
pub const PROBE_TIMEOUT: Duration = Duration::from_secs(2);

/// `GET /healthz` on a fresh connection: the status, or what went wrong.
pub async fn healthz(addr: SocketAddr) -> String {
    let probe = async {
        let mut stream = TcpStream::connect(addr).await.ok()?;
        stream
            .write_all(b"GET /healthz HTTP/1.1\r\nhost: raceline\r\nconnection: close\r\n\r\n")
            .await
            .ok()?;
        let mut head = [0u8; 12];
        stream.read_exact(&mut head).await.ok()?;
        Some(String::from_utf8_lossy(&head[9..12]).to_string())
    };
    match tokio::time::timeout(PROBE_TIMEOUT, probe).await {
        Ok(Some(status)) => status,
        Ok(None) => "closed".into(),
        Err(_) => "timeout".into(),
    }
}

/// gRPC health on a fresh connection: `SERVING`, or what went wrong.
pub async fn grpc_health(addr: SocketAddr) -> String {
    use tonic_health::pb::health_client::HealthClient;
    use tonic_health::pb::HealthCheckRequest;
    let probe = async {
        let channel = tonic::transport::Endpoint::from_shared(format!("http://{addr}"))
            .ok()?
            .connect()
            .await
            .ok()?;
        let reply = HealthClient::new(channel)
            .check(HealthCheckRequest {
                service: String::new(),
            })
            .await
            .ok()?;
        Some(reply.into_inner().status)
    };
    match tokio::time::timeout(PROBE_TIMEOUT, probe).await {
        Ok(Some(1)) => "SERVING".into(),
        Ok(Some(other)) => format!("status {other}"),
        Ok(None) => "error".into(),
        Err(_) => "timeout".into(),
    }
}
