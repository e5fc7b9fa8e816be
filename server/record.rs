//! The Step stream as a Rerun recording (`.rrd`), and Rerun's own decoder reading one back.
//!
//! Schema (DESIGN.md): timeline `step`; `map` (static image), `robots` (points, labels,
//! colours), `robots/footprints` (boxes), `links` (the capped graph, one strip per link),
//! `stars` (each link coloured by the robot that listens — its star), `goals` (points),
//! `trails` (line strips), `beliefs/<i>` (bar charts), `team/belief` (bar chart),
//! `team/correct` (scalar 0/1).

use std::collections::BTreeSet;
use std::path::Path;

use anyhow::Context;

use crate::mission::{Step, argmax, team_belief};
use crate::world::MapImage;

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

/// Writes one mission into an `.rrd` file as its steps arrive.
pub struct Recorder {
    rec: rerun::RecordingStream,
    trails: Vec<Vec<[f32; 2]>>,
    truth: Option<usize>,
}

impl Recorder {
    pub fn create(path: &Path, mission_id: &str, map: &MapImage, truth: Option<usize>) -> anyhow::Result<Self> {
        let rec = rerun::RecordingStreamBuilder::new("mapswarm")
            .recording_id(mission_id)
            .save(path)
            .with_context(|| format!("creating {}", path.display()))?;
        rec.log_static("map", &rerun::EncodedImage::from_file_contents(map.to_png()))?;
        Ok(Self {
            rec,
            trails: Vec::new(),
            truth,
        })
    }

    pub fn step(&mut self, step: &Step) -> anyhow::Result<()> {
        let rec = &self.rec;
        rec.set_time_sequence("step", step.t as i64);
        let n = step.positions.len();
        if self.trails.len() != n {
            self.trails = vec![Vec::new(); n];
        }
        let live: Vec<usize> = (0..n).filter(|&i| step.active[i]).collect();
        let colours: Vec<rerun::Color> = live
            .iter()
            .map(|&i| {
                let [r, g, b] = robot_colour(i);
                rerun::Color::from_rgb(r, g, b)
            })
            .collect();
        let pts: Vec<(f32, f32)> = live.iter().map(|&i| (step.positions[i][0], step.positions[i][1])).collect();
        rec.log(
            "robots",
            &rerun::Points2D::new(pts.clone())
                .with_colors(colours.clone())
                .with_labels(live.iter().map(|i| format!("r{i}")))
                .with_radii([(step.view as f32 / 8.0).max(0.5)]),
        )?;
        let side = step.view as f32;
        rec.log(
            "robots/footprints",
            &rerun::Boxes2D::from_centers_and_sizes(pts.clone(), std::iter::repeat_n((side, side), pts.len())).with_colors(colours.clone()),
        )?;
        let segs: Vec<Vec<(f32, f32)>> = step
            .links
            .iter()
            .map(|[from, to]| {
                vec![
                    (step.positions[*from][0], step.positions[*from][1]),
                    (step.positions[*to][0], step.positions[*to][1]),
                ]
            })
            .collect();
        rec.log(
            "links",
            &rerun::LineStrips2D::new(segs.clone()).with_radii([(side / 16.0).max(0.1)]),
        )?;
        let star_colours: Vec<rerun::Color> = step
            .links
            .iter()
            .map(|[_, to]| {
                let [r, g, b] = robot_colour(*to);
                rerun::Color::from_rgb(r, g, b)
            })
            .collect();
        rec.log(
            "stars",
            &rerun::LineStrips2D::new(segs)
                .with_colors(star_colours)
                .with_labels(step.links.iter().map(|[_, to]| format!("S{} of r{to}", step.stars[*to].len()))),
        )?;
        let goals: Vec<(f32, f32)> = live.iter().map(|&i| (step.goals[i][0], step.goals[i][1])).collect();
        rec.log(
            "goals",
            &rerun::Points2D::new(goals)
                .with_colors(colours.clone())
                .with_radii([(side / 5.0).max(0.5)]),
        )?;
        for &i in &live {
            self.trails[i].push(step.positions[i]);
        }
        let trails: Vec<Vec<(f32, f32)>> = live
            .iter()
            .map(|&i| self.trails[i].iter().map(|p| (p[0], p[1])).collect())
            .collect();
        rec.log("trails", &rerun::LineStrips2D::new(trails).with_colors(colours))?;
        for &i in &live {
            if !step.beliefs[i].is_empty() {
                rec.log(format!("beliefs/{i}"), &rerun::BarChart::new(step.beliefs[i].clone()))?;
            }
        }
        let team = team_belief(&step.beliefs, &step.active);
        if !team.is_empty() {
            rec.log("team/belief", &rerun::BarChart::new(team.clone()))?;
            if let Some(truth) = self.truth {
                rec.log(
                    "team/correct",
                    &rerun::Scalars::single(if argmax(&team) == truth { 1.0 } else { 0.0 }),
                )?;
            }
        }
        Ok(())
    }

    /// Flushes everything to disk.
    pub fn finish(self) -> anyhow::Result<()> {
        self.rec
            .flush_blocking()
            .map_err(|e| anyhow::anyhow!("flushing the recording: {e}"))?;
        Ok(())
    }
}

/// What a recording holds, read back with Rerun's decoder.
#[derive(Debug, Default, Clone, serde::Serialize)]
pub struct RrdSummary {
    pub entities: BTreeSet<String>,
    /// Distinct values of the `step` timeline.
    pub steps: BTreeSet<i64>,
    pub chunks: usize,
    pub bytes: u64,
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
        if let re_log_types::LogMsg::ArrowMsg(_, arrow) = msg? {
            let chunk = re_chunk::Chunk::from_arrow_msg(&arrow)?;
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
    }
    Ok(summary)
}
