//! What this process counts as it runs, for `GET /metrics` (the rest is read from the store
//! at each scrape): the store errors its requests met, and the robot-steps its missions and
//! evaluations ran.

use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;

use crate::store::JobKind;

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct KindLabel {
    pub kind: String,
}

#[derive(Default)]
pub struct ProcessMetrics {
    pub store_errors: Counter,
    pub robot_steps: Family<KindLabel, Counter>,
}

impl ProcessMetrics {
    pub fn store_error(&self) {
        self.store_errors.inc();
    }

    pub fn robot_steps(&self, kind: JobKind, steps: u64) {
        self.robot_steps
            .get_or_create(&KindLabel {
                kind: kind.as_str().into(),
            })
            .inc_by(steps);
    }
}
