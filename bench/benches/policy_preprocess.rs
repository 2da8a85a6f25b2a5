//! Criterion benchmark of the policy adapters' image preprocessing (issue 4), the one part of a
//! proposal that is neither a network call nor a few hundred floats of sampler arithmetic:
//! `[C, 3, H, W]` u8 camera images to the network's normalised f32 input, for C = 3 cameras at
//! 480 x 640 (the rig's cameras), kept at full size or resized bilinearly to the sizes the
//! bench packages use. Throughput is in input bytes; the limits to compare with are the
//! machine's read bandwidth (`autointervene bench` measures it) and a 30 Hz control cycle.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use policy_adapters::preprocess::{ChannelOrder, ImagePreprocessor, Pixels, Resize};
use std::hint::black_box;

const CAMERAS: usize = 3;
const IN_H: usize = 480;
const IN_W: usize = 640;

fn preprocess(c: &mut Criterion) {
    let pixels: Vec<u8> = (0..CAMERAS * 3 * IN_H * IN_W)
        .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
        .collect();
    let mut group = c.benchmark_group("policy_preprocess");
    group.throughput(Throughput::Bytes(pixels.len() as u64));
    for (name, resize, out_h, out_w) in [
        ("none/480x640", Resize::None, IN_H, IN_W),
        ("bilinear/240x320", Resize::Bilinear, 240, 320),
        ("bilinear/224x224", Resize::Bilinear, 224, 224),
        ("nearest/240x320", Resize::Nearest, 240, 320),
    ] {
        let mut pre = ImagePreprocessor::new(
            resize,
            ChannelOrder::Rgb,
            [0.485, 0.456, 0.406],
            [0.229, 0.224, 0.225],
            out_h,
            out_w,
        );
        let mut out = vec![0.0; pre.output_len(CAMERAS)];
        group.bench_function(format!("3x{name}"), |b| {
            b.iter(|| {
                pre.run(Pixels::U8(&pixels), CAMERAS, IN_H, IN_W, &mut out);
                black_box(&out);
            })
        });
    }
    group.finish();
}

criterion_group!(benches, preprocess);
criterion_main!(benches);
