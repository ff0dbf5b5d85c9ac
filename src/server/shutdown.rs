//! Shutdown: the signal that starts it and the drain both servers wait on.
//!
//! On the signal the service marks itself not ready (`/readyz` 503, gRPC health
//! `NOT_SERVING`), both servers stop accepting connections and finish the requests they have,
//! whose jobs the pool runs to completion; then the worker threads are joined.

use tokio::sync::watch;

/// Resolves on SIGTERM (Unix) or Ctrl-C.
pub async fn terminate_signal() {
    let ctrl_c = async {
        if tokio::signal::ctrl_c().await.is_err() {
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        () = ctrl_c => {}
        () = term => {}
    }
}

/// A one-shot broadcast "start draining" that any number of servers can wait on.
#[derive(Debug, Clone)]
pub struct Drain {
    tx: watch::Sender<bool>,
}

impl Default for Drain {
    fn default() -> Self {
        Drain::new()
    }
}

impl Drain {
    /// Not started.
    pub fn new() -> Drain {
        Drain {
            tx: watch::channel(false).0,
        }
    }

    /// Start draining (idempotent).
    pub fn start(&self) {
        self.tx.send_replace(true);
    }

    /// A future that resolves once draining has started.
    pub fn signal(&self) -> impl std::future::Future<Output = ()> + Send + 'static {
        let mut rx = self.tx.subscribe();
        async move {
            let _ = rx.wait_for(|started| *started).await;
        }
    }
}
