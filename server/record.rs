//! The Step stream as a Rerun recording (`.rrd`, and live to the service's gRPC proxy), and
//! Rerun's own decoder reading one back.
//!
//! Schema (DESIGN.md "Recording schema"): timeline `step`. Everything drawn in map pixels
//! is under `world/`, the map's own 2D space, so the viewer draws it over the map:
//! `world/map` (static image, drawn first), `world/robots` (points labelled `r<i>`, one
//! colour each), `world/robots/footprints` (each robot's view square), `world/links` (the
//! capped graph, thin; lines in screen points so that they read the same on a 28 px digit
//! and a 1024 px campus), `world/stars` (each link in the colour of the robot that listens:
//! its star, labelled), `world/dropped` (links whose message was lost, faded red; only when
//! the mission's links fail), `world/goals`, `world/trails` (the last
//! [`TRAIL_STEPS`] steps: at 80 robots whole trails cover the map). Beliefs stay readable at
//! 80 robots: `beliefs/team` (one bar chart) and `beliefs/robots` (one `class × robot`
//! tensor, laid out wide under the map, where 80 columns have room). Over
//! the timeline: `team/correct` (0/1), `team/robot_accuracy` (share of robots right),
//! `class/truth` and `class/prediction`. The mission's settings are the recording's
//! properties (`mission`) and, as a markdown table, `mission/settings`; a blueprint lays it
//! all out (the map view over every robot's belief, the team's belief and the series beside
//! them).

use std::collections::BTreeSet;
use std::path::Path;
use std::time::Duration;

use anyhow::Context;

use crate::mission::{MissionSettings, Step, argmax, team_belief};
use crate::world::MapImage;

/// Entity paths of a recording.
pub mod entity {
    pub const WORLD: &str = "world";
    pub const MAP: &str = "world/map";
    pub const ROBOTS: &str = "world/robots";
    pub const FOOTPRINTS: &str = "world/robots/footprints";
    pub const LINKS: &str = "world/links";
    pub const STARS: &str = "world/stars";
    pub const DROPPED: &str = "world/dropped";
    pub const GOALS: &str = "world/goals";
    pub const TRAILS: &str = "world/trails";
    pub const TEAM_BELIEF: &str = "beliefs/team";
    pub const ROBOT_BELIEFS: &str = "beliefs/robots";
    pub const TEAM_CORRECT: &str = "team/correct";
    pub const ROBOT_ACCURACY: &str = "team/robot_accuracy";
    pub const TRUTH: &str = "class/truth";
    pub const PREDICTION: &str = "class/prediction";
    pub const SETTINGS: &str = "mission/settings";
}

/// A distinct colour per robot (golden-angle hues).
pub fn robot_colour(i: usize) -> [u8; 3] {
    let h = (i as f32 * 137.508) % 360.0;
    let (s, v) = (0.75f32, 0.95f32);
    let c = v * s;
    let x = c * (1.0 - ((h / 60.0) % 2.0 - 1.0).abs());
    let (r, g, b) = match (h / 60.0) as u32 {
        0 => (c, x, 0.0),
        1 => (x, c, 0.0),
        2 => (0.0, c, x),
        3 => (0.0, x, c),
        4 => (x, 0.0, c),
        _ => (c, 0.0, x),
    };
    let m = v - c;
    [((r + m) * 255.0) as u8, ((g + m) * 255.0) as u8, ((b + m) * 255.0) as u8]
}

/// What a recording says about its mission: its name and its settings document.
#[derive(Clone, Debug)]
pub struct MissionHeader {
    /// The recording id (the mission id).
    pub id: String,
    pub model: String,
    /// e.g. `mnist test #3`, or `uploaded map map-…`.
    pub map: String,
    pub settings: MissionSettings,
}

impl MissionHeader {
    /// (property name, label, value) of every setting.
    fn settings(&self) -> [(&'static str, &'static str, String); 14] {
        let s = &self.settings;
        [
            ("mission", "mission", self.id.clone()),
            ("model", "model", self.model.clone()),
            ("map", "map", self.map.clone()),
            ("robots", "robots N", s.robots.to_string()),
            ("delta", "δ (most neighbours)", s.delta.to_string()),
            ("horizon", "horizon T", s.horizon.to_string()),
            ("range", "range (px)", s.range.to_string()),
            ("speed", "speed (px/step)", s.speed.to_string()),
            ("view", "view (px)", s.view.size.to_string()),
            ("seed", "seed", s.seed.to_string()),
            ("policy", "policy", format!("{:?}", s.policy).to_lowercase()),
            ("communication", "communication", format!("{:?}", s.comm).to_lowercase()),
            ("removals", "removals", format!("{:?}", s.removals)),
            (
                "links",
                "links",
                format!("drop {} · late {} · jitter {}", s.links.drop, s.links.late, s.links.jitter),
            ),
        ]
    }

    fn settings_markdown(&self) -> String {
        let mut md = format!("**Mission {}**\n\n| setting | value |\n|---|---|\n", self.id);
        for (_, label, value) in self.settings() {
            md.push_str(&format!("| {label} | {value} |\n"));
        }
        md
    }

    /// The settings as the recording's properties (the viewer shows them with the recording).
    fn properties(&self) -> rerun::AnyValues {
        self.settings()
            .into_iter()
            .fold(rerun::AnyValues::default(), |values, (name, _, value)| {
                values.with_component_from_data(
                    name,
                    std::sync::Arc::new(rerun::external::arrow::array::StringArray::from(vec![value])),
                )
            })
    }
}

/// Steps of trail a recording draws behind each robot.
pub const TRAIL_STEPS: usize = 4;

/// Teams larger than this are drawn small and faint (their robots, goals and stars).
const BIG_TEAM: usize = 20;

/// The viewer's layout: the map with everything on it over every robot's belief (a wide
/// `class × robot` strip, readable at 80 robots), and beside them the team's belief, the
/// series over the steps and the settings.
fn blueprint() -> rerun::blueprint::Blueprint {
    use rerun::blueprint::{BarChartView, Blueprint, Horizontal, Spatial2DView, TensorView, TextDocumentView, TimeSeriesView, Vertical};
    Blueprint::new(
        Horizontal::new([
            Vertical::new([
                Spatial2DView::new("Mission").with_origin(entity::WORLD).into(),
                TensorView::new("Every robot's belief (class × robot)")
                    .with_origin(entity::ROBOT_BELIEFS)
                    .into(),
            ])
            .with_row_shares([2.2, 1.0])
            .into(),
            Vertical::new([
                BarChartView::new("Team belief").with_origin(entity::TEAM_BELIEF).into(),
                TimeSeriesView::new("Team correct, robots right").with_origin("team").into(),
                TimeSeriesView::new("True and predicted class").with_origin("class").into(),
                TextDocumentView::new("Settings").with_origin(entity::SETTINGS).into(),
            ])
            .into(),
        ])
        .with_column_shares([2.0, 1.0]),
    )
}

/// The blueprint's messages, made once and sent again into every recording: making them
/// allocates a temporary in-memory recording in the Rerun SDK that is never freed (~0.1 MB
/// each time, measured), so a server that made them per mission grew with every mission.
/// The layout is the same for every mission, so one blueprint id serves them all.
fn blueprint_messages() -> anyhow::Result<&'static [re_log_types::LogMsg]> {
    static MESSAGES: std::sync::OnceLock<Vec<re_log_types::LogMsg>> = std::sync::OnceLock::new();
    if let Some(m) = MESSAGES.get() {
        return Ok(m);
    }
    let (rec, storage) = rerun::RecordingStreamBuilder::new("mapswarm").memory()?;
    blueprint().send(
        &rec,
        rerun::blueprint::BlueprintActivation {
            make_active: true,
            make_default: true,
        },
    )?;
    rec.flush_blocking()?;
    let blueprint_only: Vec<re_log_types::LogMsg> = storage.take().into_iter().filter(|m| !m.store_id().is_recording()).collect();
    Ok(MESSAGES.get_or_init(|| blueprint_only))
}

/// Robot `i`'s colour, at opacity `alpha` (of 255) in a big team.
fn faint(i: usize, big: bool, alpha: u8) -> rerun::Color {
    let [r, g, b] = robot_colour(i);
    rerun::Color::from_unmultiplied_rgba(r, g, b, if big { alpha } else { 255 })
}

/// Each link `[from, to]` of a step as a segment between the two robots, in map pixels.
fn segments(step: &Step, links: &[[usize; 2]]) -> Vec<Vec<(f32, f32)>> {
    let at = |i: usize| (step.positions[i][0], step.positions[i][1]);
    links.iter().map(|&[from, to]| vec![at(from), at(to)]).collect()
}

/// Writes one mission into an `.rrd` file — and, when given a proxy URL, streams it live
/// to that Rerun gRPC proxy as the same recording — as its steps arrive.
pub struct Recorder {
    rec: rerun::RecordingStream,
    live: bool,
    trails: Vec<Vec<[f32; 2]>>,
    truth: Option<usize>,
    /// The mission's links fail: each step logs its lost ones.
    lossy: bool,
}

impl Recorder {
    pub fn create(path: &Path, header: &MissionHeader, map: &MapImage, truth: Option<usize>, live: Option<&str>) -> anyhow::Result<Self> {
        let file = rerun::sink::FileSink::new(path).with_context(|| format!("creating {}", path.display()))?;
        let builder = rerun::RecordingStreamBuilder::new("mapswarm").recording_id(header.id.as_str());
        let rec = match live {
            Some(url) => builder.set_sinks((file, rerun::sink::GrpcSink::new(proxy_uri(url)?)))?,
            None => builder.set_sinks((file,))?,
        };
        Self::begin(rec, header, map, truth, live.is_some())
    }

    /// A recording streamed to the live proxy at `url` only: another machine's mission,
    /// relayed from its steps in the shared store (its file is that machine's).
    pub fn relay(url: &str, header: &MissionHeader, map: &MapImage, truth: Option<usize>) -> anyhow::Result<Self> {
        let rec = rerun::RecordingStreamBuilder::new("mapswarm")
            .recording_id(header.id.as_str())
            .set_sinks((rerun::sink::GrpcSink::new(proxy_uri(url)?),))?;
        Self::begin(rec, header, map, truth, true)
    }

    /// The recording's first messages: the layout, its name and settings, the map.
    fn begin(
        rec: rerun::RecordingStream,
        header: &MissionHeader,
        map: &MapImage,
        truth: Option<usize>,
        live: bool,
    ) -> anyhow::Result<Self> {
        for msg in blueprint_messages()? {
            rec.record_msg(msg.clone());
        }
        rec.send_recording_name(format!("{} · {} · {} robots", header.model, header.map, header.settings.robots))?;
        rec.send_property("mission", &header.properties())?;
        rec.log_static(
            entity::SETTINGS,
            &rerun::TextDocument::new(header.settings_markdown()).with_media_type(rerun::MediaType::markdown()),
        )?;
        rec.log_static(
            entity::MAP,
            &rerun::EncodedImage::from_file_contents(map.to_png()).with_draw_order(-10.0),
        )?;
        Ok(Self {
            rec,
            live,
            trails: Vec::new(),
            truth,
            lossy: !header.settings.links.is_perfect(),
        })
    }

    pub fn step(&mut self, step: &Step) -> anyhow::Result<()> {
        self.rec.set_time_sequence("step", step.t as i64);
        let n = step.positions.len();
        if self.trails.len() != n {
            self.trails = vec![Vec::new(); n];
        }
        let live: Vec<usize> = (0..n).filter(|&i| step.active[i]).collect();
        for &i in &live {
            let trail = &mut self.trails[i];
            if trail.len() > TRAIL_STEPS {
                trail.remove(0);
            }
            trail.push(step.positions[i]);
        }
        self.log_world(step, &live)?;
        self.log_beliefs(step, &live)
    }

    /// Robots, footprints, links, stars, goals and trails, in map pixels under `world/`.
    fn log_world(&self, step: &Step, live: &[usize]) -> anyhow::Result<()> {
        let rec = &self.rec;
        let colour = |i: usize| {
            let [r, g, b] = robot_colour(i);
            rerun::Color::from_rgb(r, g, b)
        };
        let colours: Vec<rerun::Color> = live.iter().map(|&i| colour(i)).collect();
        let side = step.view as f32;
        // a big team in screen points, small and faint where dozens overlap; a small one in
        // map pixels, so it grows with the zoom
        let big = step.positions.len() > BIG_TEAM;
        let ui = rerun::components::Radius::new_ui_points;
        let pts: Vec<(f32, f32)> = live.iter().map(|&i| (step.positions[i][0], step.positions[i][1])).collect();
        rec.log(
            entity::ROBOTS,
            &rerun::Points2D::new(pts.clone())
                .with_colors(colours.clone())
                .with_labels(live.iter().map(|i| format!("r{i}")))
                .with_radii([if big { ui(3.0) } else { (side / 4.0).max(0.5).into() }]),
        )?;
        rec.log(
            entity::FOOTPRINTS,
            &rerun::Boxes2D::from_centers_and_sizes(pts, std::iter::repeat_n((side, side), live.len()))
                .with_colors(live.iter().map(|&i| faint(i, big, 90)))
                .with_radii([ui(if big { 0.5 } else { 1.0 })]),
        )?;
        let segs = segments(step, &step.links);
        rec.log(
            entity::LINKS,
            &rerun::LineStrips2D::new(segs.clone())
                .with_radii([rerun::components::Radius::new_ui_points(0.75)])
                .with_colors([rerun::Color::from_unmultiplied_rgba(220, 220, 220, 110)]),
        )?;
        rec.log(
            entity::STARS,
            &rerun::LineStrips2D::new(segs)
                .with_colors(step.links.iter().map(|[_, to]| faint(*to, big, 70)))
                .with_radii([ui(if big { 0.6 } else { 1.5 })])
                .with_labels(step.links.iter().map(|[_, to]| format!("S{} of r{to}", step.stars[*to].len()))),
        )?;
        if self.lossy {
            rec.log(
                entity::DROPPED,
                &rerun::LineStrips2D::new(segments(step, &step.dropped))
                    .with_radii([rerun::components::Radius::new_ui_points(1.0)])
                    .with_colors([rerun::Color::from_unmultiplied_rgba(248, 81, 73, 90)])
                    .with_labels(step.dropped.iter().map(|[from, to]| format!("lost r{from}→r{to}"))),
            )?;
        }
        let goals: Vec<(f32, f32)> = live.iter().map(|&i| (step.goals[i][0], step.goals[i][1])).collect();
        rec.log(
            entity::GOALS,
            &rerun::Points2D::new(goals).with_colors(colours.clone()).with_radii([if big {
                ui(1.8)
            } else {
                (side / 6.0).max(0.4).into()
            }]),
        )?;
        let trails: Vec<Vec<(f32, f32)>> = live
            .iter()
            .map(|&i| self.trails[i].iter().map(|p| (p[0], p[1])).collect())
            .collect();
        rec.log(
            entity::TRAILS,
            &rerun::LineStrips2D::new(trails)
                .with_colors(colours)
                .with_radii([rerun::components::Radius::new_ui_points(1.0)]),
        )?;
        Ok(())
    }

    /// The team's belief, every robot's as one tensor, and the series over the steps.
    fn log_beliefs(&self, step: &Step, live: &[usize]) -> anyhow::Result<()> {
        let rec = &self.rec;
        let team = team_belief(&step.beliefs, &step.active);
        if team.is_empty() {
            return Ok(());
        }
        let classes = team.len();
        rec.log(entity::TEAM_BELIEF, &rerun::BarChart::new(team.clone()))?;
        // class × robot: a wide strip that fits under the map; a removed robot's column
        // stays, empty (zeros), so columns keep their robot ids
        let mut all = Vec::with_capacity(step.beliefs.len() * classes);
        for c in 0..classes {
            all.extend(step.beliefs.iter().map(|q| q.get(c).copied().unwrap_or(0.0)));
        }
        let tensor = rerun::datatypes::TensorData::new(
            vec![classes as u64, step.beliefs.len() as u64],
            rerun::datatypes::TensorBuffer::F32(all.into()),
        )
        .with_dim_names(["class", "robot"]);
        rec.log(entity::ROBOT_BELIEFS, &rerun::Tensor::new(tensor))?;
        let prediction = argmax(&team);
        rec.log(entity::PREDICTION, &rerun::Scalars::single(prediction as f64))?;
        if let Some(truth) = self.truth {
            rec.log(entity::TRUTH, &rerun::Scalars::single(truth as f64))?;
            rec.log(
                entity::TEAM_CORRECT,
                &rerun::Scalars::single(if prediction == truth { 1.0 } else { 0.0 }),
            )?;
            let right = live
                .iter()
                .filter(|&&i| !step.beliefs[i].is_empty() && argmax(&step.beliefs[i]) == truth)
                .count();
            rec.log(
                entity::ROBOT_ACCURACY,
                &rerun::Scalars::single(right as f64 / live.len().max(1) as f64),
            )?;
        }
        Ok(())
    }

    /// Flushes everything to disk (and to the live proxy, best effort: a proxy that is gone
    /// never keeps the file from being finished).
    pub fn finish(self) -> anyhow::Result<()> {
        let flushed = self.rec.flush_with_timeout(Duration::from_secs(10));
        match flushed {
            Err(e) if !self.live => Err(anyhow::anyhow!("flushing the recording: {e}")),
            Err(e) => {
                tracing::warn!("flushing a recording to the live proxy: {e}");
                Ok(())
            }
            Ok(()) => Ok(()),
        }
    }
}

fn proxy_uri(url: &str) -> anyhow::Result<re_uri::ProxyUri> {
    url.parse().with_context(|| format!("the live proxy URL {url}"))
}

/// What a recording holds, read back with Rerun's decoder.
#[derive(Debug, Default, Clone, serde::Serialize)]
pub struct RrdSummary {
    /// Entities of the recording itself (the blueprint's are not counted).
    pub entities: BTreeSet<String>,
    /// Distinct values of the `step` timeline.
    pub steps: BTreeSet<i64>,
    pub chunks: usize,
    pub bytes: u64,
    /// Whether a blueprint (the viewer's layout) came with it.
    pub blueprint: bool,
}

/// Decodes an `.rrd` file.
pub fn read_rrd(path: &Path) -> anyhow::Result<RrdSummary> {
    let file = std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let bytes = file.metadata()?.len();
    let reader = std::io::BufReader::new(file);
    let mut summary = RrdSummary {
        bytes,
        ..Default::default()
    };
    for msg in re_log_encoding::Decoder::<re_log_types::LogMsg>::decode_eager(reader)? {
        summarize(&mut summary, &msg?)?;
    }
    Ok(summary)
}

/// Adds one decoded message to a summary.
pub fn summarize(summary: &mut RrdSummary, msg: &re_log_types::LogMsg) -> anyhow::Result<()> {
    match msg {
        re_log_types::LogMsg::ArrowMsg(store, arrow) if store.is_recording() => {
            let chunk = re_chunk::Chunk::from_arrow_msg(arrow)?;
            summary.chunks += 1;
            summary
                .entities
                .insert(chunk.entity_path().to_string().trim_start_matches('/').to_string());
            for (name, col) in chunk.timelines() {
                if name.as_str() == "step" {
                    summary.steps.extend(col.times_raw().iter().copied());
                }
            }
        }
        re_log_types::LogMsg::ArrowMsg(..) | re_log_types::LogMsg::BlueprintActivationCommand(_) => summary.blueprint = true,
        _ => {}
    }
    Ok(())
}
