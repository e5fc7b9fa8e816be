//! The closed sets a request may name, as enums: the OpenAPI document lists their values and
//! serde refuses anything else with the field's name. Each converts into the type the
//! world, mission and evaluation code use.

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::eval::Experiment;
use crate::mission::Policy;
use crate::world::Split;

/// A dataset the service serves.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub enum DatasetName {
    #[serde(rename = "mnist")]
    Mnist,
    #[serde(rename = "campus")]
    Campus,
    #[serde(rename = "campus-clear")]
    CampusClear,
}

impl DatasetName {
    pub const ALL: [DatasetName; 3] = [DatasetName::Mnist, DatasetName::Campus, DatasetName::CampusClear];

    pub fn as_str(self) -> &'static str {
        match self {
            DatasetName::Mnist => "mnist",
            DatasetName::Campus => "campus",
            DatasetName::CampusClear => "campus-clear",
        }
    }

    pub fn description(self) -> &'static str {
        match self {
            DatasetName::Mnist => "MNIST digits, 28×28 grey (the real IDX files)",
            DatasetName::Campus => "procedural campus maps, 1024×768 RGB, with 80 clouds",
            DatasetName::CampusClear => "the same campus maps without clouds",
        }
    }
}

/// `train` or `test`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum SplitName {
    Train,
    Test,
}

impl From<SplitName> for Split {
    fn from(s: SplitName) -> Split {
        match s {
            SplitName::Train => Split::Train,
            SplitName::Test => Split::Test,
        }
    }
}

/// How robots choose goals: `learned` (as trained: sampled from G2), `greedy`, `sample`, `random`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum PolicyName {
    Learned,
    Greedy,
    Sample,
    Random,
}

impl From<PolicyName> for Policy {
    fn from(p: PolicyName) -> Policy {
        match p {
            PolicyName::Learned => Policy::Learned,
            PolicyName::Greedy => Policy::Greedy,
            PolicyName::Sample => Policy::Sample,
            PolicyName::Random => Policy::Random,
        }
    }
}

/// One of the paper's experiments.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum ExperimentName {
    Accuracy,
    Scale,
    Removal,
    Horizon,
    Links,
}

impl From<ExperimentName> for Experiment {
    fn from(e: ExperimentName) -> Experiment {
        match e {
            ExperimentName::Accuracy => Experiment::Accuracy,
            ExperimentName::Scale => Experiment::Scale,
            ExperimentName::Removal => Experiment::Removal,
            ExperimentName::Horizon => Experiment::Horizon,
            ExperimentName::Links => Experiment::Links,
        }
    }
}
