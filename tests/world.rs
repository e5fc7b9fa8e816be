//! The world: datasets, crops, motion, the communication graph, δ cap and star decomposition.

use std::collections::BTreeSet;

use mapswarm::world::*;
use proptest::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn assets() -> std::path::PathBuf {
    std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("assets")
}

#[test]
fn mnist_test_split_has_the_canonical_label_counts() {
    let ds = MnistDataset::open(&assets().join("mnist"), Split::Test).unwrap();
    assert_eq!(ds.len(), 10_000);
    assert_eq!(ds.map_size(), (28, 28));
    let mut counts = [0usize; 10];
    for i in 0..ds.len() {
        counts[ds.label(i).unwrap()] += 1;
    }
    assert_eq!(counts, [980, 1135, 1032, 1010, 982, 892, 958, 1028, 974, 1009]);
    let s = ds.get(0).unwrap();
    assert_eq!(s.label, 7);
    assert_eq!(s.image.pixels.len(), 784);
    assert!(matches!(ds.get(10_000), Err(WorldError::IndexOutOfRange { .. })));
}

#[test]
fn mnist_train_split_loads() {
    let ds = MnistDataset::open(&assets().join("mnist"), Split::Train).unwrap();
    assert_eq!(ds.len(), 60_000);
}

fn write_gz(path: &std::path::Path, bytes: &[u8]) {
    use std::io::Write;
    let mut enc = flate2::write::GzEncoder::new(std::fs::File::create(path).unwrap(), flate2::Compression::fast());
    enc.write_all(bytes).unwrap();
    enc.finish().unwrap();
}

#[test]
fn truncated_or_wrong_idx_files_are_errors_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let raw = std::fs::read(assets().join("mnist/t10k-labels-idx1-ubyte.gz")).unwrap();
    std::fs::write(dir.path().join("t10k-labels-idx1-ubyte.gz"), &raw).unwrap();
    // Truncated image file: a header for 10,000 images and only 100 of them.
    let mut header = vec![0, 0, 8, 3, 0, 0, 0x27, 0x10, 0, 0, 0, 28, 0, 0, 0, 28];
    header.extend(vec![0u8; 784 * 100]);
    let images = dir.path().join("t10k-images-idx3-ubyte.gz");
    write_gz(&images, &header);
    let err = MnistDataset::open(dir.path(), Split::Test)
        .err()
        .expect("truncated file must fail")
        .to_string();
    assert!(err.contains("t10k-images-idx3-ubyte"), "{err}");
    assert!(err.contains("truncated"), "{err}");
    // Wrong magic number.
    let mut bad = header.clone();
    bad[3] = 1;
    write_gz(&images, &bad);
    let err = MnistDataset::open(dir.path(), Split::Test).err().unwrap().to_string();
    assert!(err.contains("magic"), "{err}");
    // Not gzip at all, garbage.
    std::fs::write(dir.path().join("t10k-images-idx3-ubyte.gz"), [0x1f, 0x8b, 1, 2, 3]).unwrap();
    assert!(MnistDataset::open(dir.path(), Split::Test).is_err());
    // Empty file.
    std::fs::write(&images, []).unwrap();
    assert!(MnistDataset::open(dir.path(), Split::Test).is_err());
}

#[test]
fn campus_maps_are_deterministic_and_classes_differ() {
    let ds = CampusDataset::new(Split::Test, true);
    assert_eq!(ds.len(), 2000);
    let a = ds.get(0).unwrap();
    let b = ds.get(0).unwrap();
    assert_eq!((a.image.width, a.image.height, a.image.channels), (1024, 768, 3));
    assert_eq!(a.image.to_png(), b.image.to_png());
    let c = ds.get(1).unwrap();
    assert_ne!(a.label, c.label);
    let diff = a.image.pixels.iter().zip(&c.image.pixels).filter(|(x, y)| x != y).count();
    assert!(
        diff > a.image.pixels.len() / 4,
        "two classes should look different ({diff} bytes differ)"
    );
    assert_eq!(CampusDataset::new(Split::Train, true).len(), 20_000);
}

#[test]
fn clouds_cover_about_forty_percent() {
    let clear = CampusDataset::new(Split::Test, false);
    let cloudy = CampusDataset::new(Split::Test, true);
    let mut total = 0.0;
    for i in 0..3 {
        total += cloud_cover(&clear.get(i).unwrap().image, &cloudy.get(i).unwrap().image);
    }
    let cover = total / 3.0;
    assert!((0.30..=0.50).contains(&cover), "clouds cover {:.1}%", cover * 100.0);
}

#[test]
fn crops_stay_inside_the_map_and_report_their_share() {
    let pixels: Vec<u8> = (0..28 * 28).map(|i| (i % 256) as u8).collect();
    let map = MapImage::new(28, 28, 1, pixels);
    let view = ViewSpec { size: 4, encoder_size: 4 };
    assert!((view.percent_of(28, 28) - 2.04).abs() < 0.01);
    let mut out = vec![0.0; 16];
    let sensed = SensedMap::new(&map, view);
    crop_into(&sensed, [0.0, 0.0], view, &mut out); // clamped to the top-left corner
    assert_eq!(out[0], map.at(0, 0, 0));
    crop_into(&sensed, [100.0, 100.0], view, &mut out); // clamped to the bottom-right corner
    assert_eq!(out[15], map.at(27, 27, 0));
    crop_into(&sensed, [14.0, 14.0], view, &mut out);
    assert_eq!(out[0], map.at(12, 12, 0));
}

#[test]
fn motion_is_bounded_and_stays_in_the_map() {
    let bounds = valid_box(28, 28, 4);
    let p = move_toward([2.0, 2.0], [26.0, 2.0], 6.0, bounds);
    assert_eq!(p, [8.0, 2.0]);
    let p = move_toward([2.0, 2.0], [3.0, 2.0], 6.0, bounds);
    assert_eq!(p, [3.0, 2.0]);
    let p = move_toward([25.0, 25.0], [100.0, 100.0], 50.0, bounds);
    assert!(p[0] <= 26.0 && p[1] <= 26.0);
}

#[test]
fn complete_slots_pad_and_truncate() {
    let first = CompleteHearing::FirstSlots;
    let slots = complete_slots(&[true, true, true], 4, 4, first);
    assert_eq!(slots[0], vec![Some(1), Some(2), None, None]);
    let slots = complete_slots(&[true; 80], 4, 4, first);
    assert_eq!(slots[79], vec![Some(0), Some(1), Some(2), Some(3)]);
    assert_eq!(slots[1], vec![Some(0), Some(2), Some(3), Some(4)]);
}

#[test]
fn complete_hearing_all_others_lists_every_active_robot_in_whole_folds() {
    let all = CompleteHearing::AllOthers;
    assert_eq!(complete_width(80, 4, all), 80);
    assert_eq!(complete_width(5, 4, all), 4);
    assert_eq!(complete_width(7, 4, all), 8);
    assert_eq!(complete_width(3, 4, all), 4);
    assert_eq!(complete_width(80, 4, CompleteHearing::FirstSlots), 4);
    let mut active = vec![true; 7];
    active[3] = false;
    let slots = complete_slots(&active, 4, complete_width(7, 4, all), all);
    assert_eq!(slots[0], vec![Some(1), Some(2), Some(4), Some(5), Some(6), None, None, None]);
    assert!(slots[3].iter().all(Option::is_none), "a removed robot hears nobody");
    // With N−1 others or fewer, both readings hear the same robots.
    for n in 2..=5 {
        let active = vec![true; n];
        assert_eq!(
            complete_slots(&active, 4, 4, all),
            complete_slots(&active, 4, 4, CompleteHearing::FirstSlots)
        );
    }
}

fn positions(n: usize, seed: u64) -> Vec<[f32; 2]> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    start_positions(n, 100, 80, 4, &mut rng)
}

proptest! {
    #[test]
    fn stars_union_is_the_capped_graph(n in 1usize..40, delta in 1usize..6, range in 1.0f32..80.0, seed in any::<u64>()) {
        let pos = positions(n, seed);
        let mut active = vec![true; n];
        if n > 3 { active[n / 2] = false; }
        let full = CommGraph::within_range(&pos, &active, range);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let capped = full.cap_degree(delta, &mut rng);
        let stars = decompose(&capped);
        prop_assert_eq!(&stars, &full.stars(delta, &mut ChaCha8Rng::seed_from_u64(seed)), "the stars drawn directly");
        prop_assert_eq!(stars.len(), n);
        let union: BTreeSet<(usize, usize)> = stars.iter().flat_map(|s| s.leaves.iter().map(move |&j| (j, s.center))).collect();
        prop_assert_eq!(&union, &capped.links);
        for s in &stars {
            prop_assert!(s.degree() <= delta);
            // a robot keeps all its neighbours when it has at most δ
            prop_assert_eq!(s.degree(), full.neighbours[s.center].len().min(delta));
            for &j in &s.leaves {
                prop_assert!(j != s.center);
                prop_assert!(active[j] && active[s.center]);
                let d = ((pos[j][0] - pos[s.center][0]).powi(2) + (pos[j][1] - pos[s.center][1]).powi(2)).sqrt();
                prop_assert!(d <= range + 1e-3, "edge of length {} beyond range {}", d, range);
            }
        }
    }

    #[test]
    fn the_same_seed_gives_the_same_graph(n in 2usize..30, delta in 1usize..5, seed in any::<u64>()) {
        let pos = positions(n, seed);
        let active = vec![true; n];
        let g = CommGraph::within_range(&pos, &active, 40.0);
        let a = g.cap_degree(delta, &mut ChaCha8Rng::seed_from_u64(seed));
        let b = g.cap_degree(delta, &mut ChaCha8Rng::seed_from_u64(seed));
        prop_assert_eq!(a, b);
    }

    #[test]
    fn the_range_graph_is_symmetric_ascending_and_links_every_pair_in_range(n in 2usize..30, seed in any::<u64>()) {
        let pos = positions(n, seed);
        let active: Vec<bool> = (0..n).map(|i| i % 7 != 3).collect();
        let g = CommGraph::within_range(&pos, &active, 30.0);
        for (i, list) in g.neighbours.iter().enumerate() {
            prop_assert!(list.windows(2).all(|w| w[0] < w[1]), "ascending: {:?}", list);
            for &j in list {
                prop_assert!(g.neighbours[j].contains(&i));
            }
            for j in (0..n).filter(|&j| j != i && active[i] && active[j]) {
                let (dx, dy) = (pos[i][0] - pos[j][0], pos[i][1] - pos[j][1]);
                prop_assert_eq!(list.contains(&j), dx * dx + dy * dy <= 900.0);
            }
        }
    }
}

#[test]
fn an_image_folder_is_a_dataset_with_a_seeded_split() {
    let dir = tempfile::tempdir().unwrap();
    for (class, shade) in [("cats", 40u8), ("dogs", 200u8)] {
        std::fs::create_dir_all(dir.path().join(class)).unwrap();
        for k in 0..5 {
            let img = image::RgbImage::from_pixel(40 + k, 30, image::Rgb([shade, shade, shade]));
            img.save(dir.path().join(class).join(format!("{k}.png"))).unwrap();
        }
    }
    std::fs::write(dir.path().join("cats/notes.txt"), "not an image").unwrap();
    let train = FolderDataset::open(dir.path(), Split::Train, 0).unwrap();
    let test = FolderDataset::open(dir.path(), Split::Test, 0).unwrap();
    assert_eq!(train.class_names(), ["cats".to_string(), "dogs".to_string()]);
    assert_eq!((train.len(), test.len()), (8, 2));
    let s = train.get(0).unwrap();
    assert_eq!(
        (s.image.width, s.image.height),
        train.map_size(),
        "every map has the first image's size"
    );
    assert!(FolderDataset::open(&dir.path().join("missing"), Split::Train, 0).is_err());
    let spec: DatasetSpec = format!("folder:{}", dir.path().display()).parse().unwrap();
    assert_eq!(open_dataset(&spec, Split::Test, dir.path()).unwrap().len(), 2);
}

#[test]
fn a_sensed_campus_view_is_the_area_average_of_its_window() {
    let map = render_campus(2, 5, Season::Summer, 80, 9);
    let view = ViewSpec {
        size: 64,
        encoder_size: 16,
    };
    let sensed = SensedMap::new(&map, view);
    assert_eq!((sensed.scale, sensed.image.width, sensed.image.height), (4, 256, 192));
    assert_eq!((sensed.width, sensed.height), (1024, 768));
    let mut out = vec![0.0; 3 * 16 * 16];
    // centre (300, 200): window corner (268, 168), on the 4-pixel grid
    crop_into(&sensed, [300.0, 200.0], view, &mut out);
    for (oy, ox, ch) in [(0, 0, 0), (7, 11, 1), (15, 15, 2)] {
        let sum: u32 = (0..4)
            .flat_map(|dy| (0..4).map(move |dx| (dx, dy)))
            .map(|(dx, dy)| map.pixels[((168 + oy * 4 + dy) * 1024 + 268 + ox * 4 + dx) * 3 + ch] as u32)
            .sum();
        let expected = ((sum + 8) / 16) as f32 / 255.0;
        assert_eq!(out[(ch * 16 + oy) * 16 + ox], expected, "pixel ({ox}, {oy}) channel {ch}");
    }
    // a view never reads past the map's edge
    crop_into(&sensed, [1023.0, 767.0], view, &mut out);
    let corner = (2 * 16 + 15) * 16 + 15;
    assert_eq!(out[corner], sensed.image.at(255, 191, 2));
}
