//! Criterion benchmark of recording (issue 9): what the recorder thread spends per 30 Hz policy
//! step on three 480 x 640 cameras. JPEG encoding (`jpeg-encoder`, quality 90) and decoding
//! (`zune-jpeg`) of one frame, and one whole step written through `RecordingWriter` (three
//! JPEG images, `/frames`, `/step`, seven `/command` rows, zstd chunks). The images are a
//! smooth gradient with pixel noise (camera-like: neither flat nor white noise). The limit to
//! compare with is the step period, 33.3 ms, on one core (the recorder has one thread).

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use robot::camera::Frame;
use runtime::record::*;
use runtime::recording::{decode_jpeg, encode_jpeg, RecordingWriter, WriterOptions};
use std::hint::black_box;
use std::sync::Arc;
use std::time::Duration;

const H: usize = 480;
const W: usize = 640;

fn image(seed: usize) -> Vec<u8> {
    let mut rgb = vec![0u8; H * W * 3];
    for y in 0..H {
        for x in 0..W {
            let p = (y * W + x) * 3;
            let noise = ((p + seed).wrapping_mul(2_654_435_761) >> 27) & 15;
            rgb[p] = ((x * 200 / W) + noise) as u8;
            rgb[p + 1] = ((y * 200 / H) + noise) as u8;
            rgb[p + 2] = (((x + y) * 100 / (W + H)) + 60 + noise) as u8;
        }
    }
    rgb
}

fn recording(c: &mut Criterion) {
    let rgb = image(0);
    let mut jpeg = Vec::new();
    let mut group = c.benchmark_group("recording");
    group.throughput(Throughput::Elements(1));
    group.bench_function("jpeg_encode/480x640/q90", |b| {
        b.iter(|| {
            encode_jpeg(&mut jpeg, black_box(&rgb), W, H, 90).unwrap();
            black_box(&jpeg);
        })
    });
    encode_jpeg(&mut jpeg, &rgb, W, H, 90).unwrap();
    group.bench_function("jpeg_decode/480x640/q90", |b| {
        b.iter(|| black_box(decode_jpeg(black_box(&jpeg)).unwrap()))
    });

    let dir = tempfile::tempdir().unwrap();
    let cameras = vec!["top".to_string(), "left".to_string(), "right".to_string()];
    let start = EpisodeStart {
        episode: 0,
        time: Duration::ZERO,
        setup: Default::default(),
        start: robot::rig::Authority::Policy,
        policy: None,
        memory: None,
        thresholds: None,
        config: String::new(),
        cameras: cameras.clone(),
        action_hz: 30.0,
        rig_hz: 200.0,
        switching: None,
    };
    let frames: Arc<Vec<Frame>> = Arc::new(
        (0..3)
            .map(|k| Frame {
                time: Duration::ZERO,
                seq: 0,
                width: W,
                height: H,
                rgb: image(k),
            })
            .collect(),
    );
    let mut writer = RecordingWriter::create(
        &dir.path().join("bench.mcap"),
        &start,
        WriterOptions::default(),
    )
    .unwrap();
    let mut step = 0u64;
    group.bench_function("step/3x480x640", |b| {
        b.iter(|| {
            let t = Duration::from_millis(step * 33);
            writer
                .write(&Record::Frames(FrameSet {
                    step,
                    frames: frames.clone(),
                }))
                .unwrap();
            writer
                .write(&Record::Step(StepRecord {
                    step,
                    time: t,
                    authority: robot::rig::Authority::Policy,
                    state: vec![0.1; 28],
                    action: vec![0.2; 14],
                    leader: vec![0.2; 14],
                    frame_seq: vec![step; 3],
                    proposal: Some(step / 6),
                }))
                .unwrap();
            for k in 0..7 {
                writer
                    .write(&Record::Command(CommandRecord {
                        time: t + Duration::from_millis(5 * k),
                        authority: robot::rig::Authority::Policy,
                        submitted: Some(vec![0.2; 14]),
                        targets: vec![0.2; 14],
                    }))
                    .unwrap();
            }
            step += 1;
        })
    });
    group.finish();
}

criterion_group!(benches, recording);
criterion_main!(benches);
