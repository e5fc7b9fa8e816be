//! Live from any node: an API node's Rerun proxy carries every running mission of the
//! deployment, not only those its own threads fly. For each mission another process runs,
//! a relay thread reads its steps from the shared store as they arrive (as the event
//! streams do) and records them into this node's proxy, so `rerun --connect` to any API
//! node shows any mission while it runs. Workers open no port and need no address.

use std::collections::HashSet;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::Context;

use super::MissionSpec;
use super::mission::{mission_header, mission_map};
use super::{Engine, EngineInner};
use crate::mission::Step;
use crate::record::Recorder;

/// How often the relay looks for missions and for their new steps.
const POLL: Duration = Duration::from_millis(100);
/// Missions relayed at once; past it the newest wait for a free relay.
const MAX_RELAYS: usize = 32;

/// Starts the relay of this node (which has a shared store and a live proxy at `url`).
pub fn spawn_relay(state: &Engine, url: String) -> std::io::Result<std::thread::JoinHandle<()>> {
    let state = state.clone();
    std::thread::Builder::new().name("mapswarm-relay".into()).spawn(move || {
        // This process's own claims stream to the proxy themselves.
        let own = crate::store::owner_prefix(&super::host_name(), std::process::id());
        let relayed: Arc<Mutex<HashSet<String>>> = Arc::default();
        while !state.is_stopping() {
            match state.store.running_missions() {
                Ok(running) => {
                    for (id, request, owner) in running {
                        if owner.is_some_and(|o| o.starts_with(&own)) {
                            continue;
                        }
                        let mut set = relayed.lock().unwrap_or_else(|p| p.into_inner());
                        if set.len() >= MAX_RELAYS || !set.insert(id.clone()) {
                            continue;
                        }
                        drop(set);
                        let (state, url, relayed) = (state.clone(), url.clone(), relayed.clone());
                        let started = std::thread::Builder::new().name("mapswarm-relay-mission".into()).spawn(move || {
                            if let Err(e) = relay(&state, &url, &id, request) {
                                tracing::warn!(mission = id, "live relay: {e:#}");
                            }
                            relayed.lock().unwrap_or_else(|p| p.into_inner()).remove(&id);
                        });
                        if let Err(e) = started {
                            tracing::warn!("live relay: {e}");
                        }
                    }
                }
                Err(e) => tracing::debug!("live relay: {e}"),
            }
            std::thread::sleep(POLL * 5);
        }
    })
}

/// Records one mission's steps into the proxy until its row says it ended.
fn relay(state: &EngineInner, url: &str, id: &str, request: serde_json::Value) -> anyhow::Result<()> {
    let spec: MissionSpec = serde_json::from_value(request).context("the mission's request")?;
    let (map, truth) = mission_map(state, &spec)?;
    let mut recorder = Recorder::relay(url, &mission_header(id, &spec), &map, truth)?;
    let mut sent = 0;
    while !state.is_stopping() {
        let lines = state.store.steps_from(id, sent, 256)?;
        if lines.is_empty() {
            let ended = state.store.job(id)?.is_none_or(|row| row.status.is_finished());
            if ended && state.store.steps_from(id, sent, 1)?.is_empty() {
                break;
            }
            std::thread::sleep(POLL);
            continue;
        }
        for line in &lines {
            let step: Step = serde_json::from_str(line).context("a stored step")?;
            recorder.step(&step)?;
        }
        sent += lines.len();
    }
    recorder.finish()
}
