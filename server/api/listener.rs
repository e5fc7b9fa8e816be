//! The accept loop every port of the server runs: HTTP/1.1 and HTTP/2 (gRPC, gRPC-web)
//! on one listener, with the limits a server open to a network needs — a deadline for a
//! request's header (which also closes an idle keep-alive connection, since waiting for
//! the next request is waiting for its header), HTTP/2 pings that drop a peer that went
//! away, and a cap on connections held at once, kept below the process's descriptor limit
//! so that an accept never fails for want of one. At the cap the loop stops accepting:
//! new clients wait in the kernel's backlog until a held connection ends or times out.

use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use axum::Router;
use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
use hyper_util::server::conn::auto;
use hyper_util::service::TowerToHyperService;
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::Semaphore;

/// Descriptors the cap leaves for everything else the process opens (store, recordings,
/// uploads, the proxy's own sockets).
const RESERVED_DESCRIPTORS: u64 = 96;

/// How a listener treats its connections (`serve --header-read-timeout-s`, …).
#[derive(Clone, Copy, Debug)]
pub struct ConnectionLimits {
    /// From a connection's first byte, or the end of its last response, to the end of the
    /// next request's header.
    pub header_read_timeout: Duration,
    /// HTTP/2: a ping this often, and the connection dropped when one goes unanswered.
    pub keep_alive_interval: Duration,
    /// Connections held at once (lowered to what the descriptor limit allows).
    pub max_connections: usize,
}

impl Default for ConnectionLimits {
    fn default() -> Self {
        Self {
            header_read_timeout: Duration::from_secs(10),
            keep_alive_interval: Duration::from_secs(20),
            max_connections: 1024,
        }
    }
}

impl ConnectionLimits {
    /// The cap in force: the configured one, or fewer when the descriptor limit is lower.
    pub fn effective_max_connections(&self) -> usize {
        let descriptors = open_files_limit();
        let room = descriptors.saturating_sub(RESERVED_DESCRIPTORS).max(8);
        self.max_connections.clamp(1, room.min(usize::MAX as u64) as usize)
    }

    fn builder(&self) -> auto::Builder<TokioExecutor> {
        let mut b = auto::Builder::new(TokioExecutor::new());
        b.http1()
            .timer(TokioTimer::new())
            .header_read_timeout(self.header_read_timeout)
            .keep_alive(true);
        b.http2()
            .timer(TokioTimer::new())
            .keep_alive_interval(self.keep_alive_interval)
            .keep_alive_timeout(self.keep_alive_interval);
        b
    }
}

/// The soft `RLIMIT_NOFILE`, raised to the hard one first (a server wants what it may have).
fn open_files_limit() -> u64 {
    let mut lim = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
    // SAFETY: getrlimit/setrlimit write to and read from a valid, owned rlimit.
    unsafe {
        if libc::getrlimit(libc::RLIMIT_NOFILE, &mut lim) != 0 {
            return 1024;
        }
        if lim.rlim_cur < lim.rlim_max {
            let raised = libc::rlimit {
                rlim_cur: lim.rlim_max,
                rlim_max: lim.rlim_max,
            };
            if libc::setrlimit(libc::RLIMIT_NOFILE, &raised) == 0 {
                lim.rlim_cur = lim.rlim_max;
            }
        }
    }
    lim.rlim_cur
}

/// The HTTP/2 client preface: a connection is HTTP/2 when its first bytes are these.
const H2_PREFACE: &[u8] = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n";

/// Waits until the first bytes tell HTTP/1 from HTTP/2, so that the protocol sniff of the
/// connection builder (which has no deadline of its own) never waits on a silent client.
async fn first_bytes_arrive(stream: &TcpStream) -> bool {
    let mut buf = [0u8; H2_PREFACE.len()];
    loop {
        match stream.peek(&mut buf).await {
            Ok(0) | Err(_) => return false,
            Ok(n) if n >= H2_PREFACE.len() || buf[..n] != H2_PREFACE[..n] => return true,
            Ok(_) => tokio::time::sleep(Duration::from_millis(5)).await,
        }
    }
}

/// Serves `app` on `listener` until `shutdown` resolves; then stops accepting and lets
/// open connections finish their requests for at most `drain`.
pub async fn serve(listener: TcpListener, app: Router, limits: ConnectionLimits, shutdown: impl Future<Output = ()>, drain: Duration) {
    let builder = Arc::new(limits.builder());
    let cap = limits.effective_max_connections();
    tracing::info!("at most {cap} connections, {:?} to send a header", limits.header_read_timeout);
    let permits = Arc::new(Semaphore::new(cap));
    let (stopping_tx, stopping) = tokio::sync::watch::channel(false);
    tokio::pin!(shutdown);
    loop {
        let permit = tokio::select! {
            p = permits.clone().acquire_owned() => match p { Ok(p) => p, Err(_) => break },
            () = &mut shutdown => break,
        };
        let stream = tokio::select! {
            accepted = listener.accept() => match accepted {
                Ok((stream, _)) => stream,
                Err(e) => {
                    // EMFILE and the like: wait for a connection to end rather than spin.
                    tracing::warn!("accept error: {e}");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
            () = &mut shutdown => break,
        };
        let _ = stream.set_nodelay(true);
        let connection = Connection {
            builder: builder.clone(),
            app: app.clone(),
            header_read_timeout: limits.header_read_timeout,
            stopping: stopping.clone(),
        };
        tokio::spawn(async move {
            connection.run(stream).await;
            drop(permit);
        });
    }
    drop(listener);
    let _ = stopping_tx.send(true);
    // Every connection holds a permit until it ends: all of them back means all ended.
    let all = u32::try_from(cap).unwrap_or(u32::MAX);
    if tokio::time::timeout(drain, permits.acquire_many(all)).await.is_err() {
        tracing::warn!("clients still connected after {drain:?}: closing them");
    }
}

/// One accepted connection and what it is served with.
struct Connection {
    builder: Arc<auto::Builder<TokioExecutor>>,
    app: Router,
    header_read_timeout: Duration,
    stopping: tokio::sync::watch::Receiver<bool>,
}

impl Connection {
    async fn run(mut self, stream: TcpStream) {
        if !matches!(
            tokio::time::timeout(self.header_read_timeout, first_bytes_arrive(&stream)).await,
            Ok(true)
        ) {
            return;
        }
        let service = TowerToHyperService::new(self.app);
        let conn = self.builder.serve_connection(TokioIo::new(stream), service);
        tokio::pin!(conn);
        tokio::select! {
            _ = conn.as_mut() => return,
            _ = self.stopping.wait_for(|s| *s) => {}
        }
        // Stopping: finish the request in flight, take no more on this connection.
        conn.as_mut().graceful_shutdown();
        let _ = conn.await;
    }
}
