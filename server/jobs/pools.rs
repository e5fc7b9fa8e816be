//! The threads of one process that run jobs, all claiming from the store (`cluster.rs`).
//! On one machine each kind has its own lane — `--workers` threads for missions, others
//! for evaluation shards and for trainings — so a long evaluation or training never holds
//! up a mission; on a shared store every thread takes any kind, missions first. With a
//! shared store there is also the catalogue of models (`artifacts.rs`) and the live relay
//! (`relay.rs`). Also here: shutdown, which gives unfinished work back to the queue.

use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

use super::{CancelReason, Engine, EngineInner, JobKind, LiveJob};

/// How long shutdown waits for running jobs to reach their next step.
const SHUTDOWN_JOIN: Duration = Duration::from_secs(6);

/// The kinds a claiming thread takes, in the order it looks for them.
pub type Lane = &'static [JobKind];

const ANY_KIND: Lane = &[JobKind::Mission, JobKind::Evaluation, JobKind::Training];

/// This process's lanes: one per thread.
fn lanes(state: &EngineInner) -> Vec<Lane> {
    if state.store.is_shared() {
        return vec![ANY_KIND; state.missions.workers];
    }
    let per_kind: [(Lane, usize); 3] = [
        (&[JobKind::Mission], state.missions.workers),
        (&[JobKind::Evaluation], state.evaluations.workers),
        (&[JobKind::Training], state.trainings.workers),
    ];
    per_kind.into_iter().flat_map(|(lane, n)| std::iter::repeat_n(lane, n)).collect()
}

/// Starts the engine's threads, after giving back the work of this machine's processes
/// that died (killed, or the machine restarted) without waiting for their leases.
pub fn start(state: &Engine) -> anyhow::Result<()> {
    release_dead_processes(state);
    let mut handles = super::cluster::spawn(state, &lanes(state))?;
    if state.store.is_shared() {
        handles.push(super::artifacts::spawn_catalogue(state)?);
        if let Some(url) = state.live_url.clone() {
            handles.push(super::relay::spawn_relay(state, url)?);
        }
    }
    *state.workers.lock().unwrap_or_else(|p| p.into_inner()) = handles;
    Ok(())
}

/// Whether process `pid` of this machine is alive.
fn alive(pid: u32) -> bool {
    // SAFETY: signal 0 checks that the process exists and sends nothing.
    let sent = unsafe { libc::kill(pid as libc::pid_t, 0) } == 0;
    sent || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM)
}

fn release_dead_processes(state: &EngineInner) {
    let host = super::host_name();
    let Ok(entries) = state.store.workers(state.lease_s) else { return };
    for w in entries
        .iter()
        .filter(|w| w.host == host && w.pid != std::process::id() && !alive(w.pid))
    {
        match state.store.release_leases_of(&crate::store::owner_prefix(&w.host, w.pid)) {
            Ok(n) => {
                tracing::info!(worker = w.id, released = n, "a dead process's work is queued again");
                let _ = state.store.remove_worker(&w.id);
            }
            Err(e) => tracing::warn!(worker = w.id, "releasing a dead process's work: {e}"),
        }
    }
}

impl EngineInner {
    /// Stops claiming, asks running jobs to stop at their next step (a mission's recording
    /// is finished), and waits a few seconds for the threads. What stopped goes back to the
    /// queue — it runs again at the next start, or on another worker; what did not stop in
    /// time keeps its lease, and is taken over when that runs out.
    pub fn shutdown(&self) {
        if self.shutting_down.swap(true, Ordering::SeqCst) {
            return;
        }
        self.shutdown_tx.send_replace(true);
        self.post_work();
        let running: Vec<Arc<LiveJob>> = self.live.lock().unwrap_or_else(|p| p.into_inner()).values().cloned().collect();
        for job in &running {
            job.cancel(CancelReason::Shutdown);
        }
        let handles: Vec<_> = std::mem::take(&mut *self.workers.lock().unwrap_or_else(|p| p.into_inner()));
        let (done_tx, done_rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for h in handles {
                let _ = h.join();
            }
            let _ = done_tx.send(());
        });
        if done_rx.recv_timeout(SHUTDOWN_JOIN).is_err() {
            tracing::warn!("jobs still running after {SHUTDOWN_JOIN:?}: their leases run out, then they run again");
        }
    }
}
