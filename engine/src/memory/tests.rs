use super::*;
use crate::synthetic::{self, Spec};
use crate::trajectory::Source;

fn traj(
    name: &str,
    steps: usize,
    views: usize,
    dim: usize,
    emb: Vec<f32>,
    actions: Vec<f32>,
) -> Trajectory {
    let a = actions.len() / steps;
    Trajectory::from_parts(
        name,
        TrajectoryMeta::default(),
        steps,
        views,
        dim,
        a,
        emb,
        Some(actions),
        None,
    )
    .unwrap()
}

fn opts(h: usize, dtype: Dtype) -> BuildOptions {
    BuildOptions {
        chunk_steps: h,
        dtype,
        shard_entries: None,
        compact: false,
    }
}

/// Two trajectories (T = 4 and 3) plus one too short for H_r = 2; C = 1, D = 2, A = 2.
fn hand_memory(dtype: Dtype) -> Memory {
    let t0 = traj(
        "t0",
        4,
        1,
        2,
        vec![3.0, 4.0, 0.0, 2.0, -1.0, 0.0, 1.0, 1.0],
        vec![0.0, 1.0, 1.0, 1.0, 2.0, 1.0, 3.0, 1.0],
    );
    let short = traj("short", 1, 1, 2, vec![1.0, 0.0], vec![100.0, 100.0]);
    let t1 = traj(
        "t1",
        3,
        1,
        2,
        vec![0.0, -5.0, 6.0, 8.0, 1.0, 0.0],
        vec![4.0, 1.0, 5.0, 1.0, 6.0, 1.0],
    );
    Memory::build(&[t0, short, t1], opts(2, dtype)).unwrap()
}

#[test]
fn entries_actions_and_sigma_by_hand() {
    let m = hand_memory(Dtype::F32);
    // t0: u = 0, 1, 2; t1: u = 0, 1; the short trajectory contributes nothing.
    assert_eq!(m.len(), 5);
    assert_eq!(m.trajectories().len(), 2);
    assert_eq!(m.trajectories()[1].name, "t1");
    assert_eq!(m.trajectories()[0].last(), 2);
    assert_eq!(m.locate(0), (0, 0));
    assert_eq!(m.locate(2), (0, 2));
    assert_eq!(m.locate(3), (1, 0));
    assert_eq!(m.locate(4), (1, 1));
    assert_eq!(m.entry_actions(2), &[2.0, 1.0, 3.0, 1.0]);
    assert_eq!(m.entry_actions(4), &[5.0, 1.0, 6.0, 1.0]);
    let ViewRows::F32(rows) = m.block(0, 0) else {
        panic!()
    };
    // Step embeddings of entries, normalised: (3,4)/5, (0,2)/2, (-1,0), (0,-5)/5, (6,8)/10.
    assert_eq!(rows, &[0.6, 0.8, 0.0, 1.0, -1.0, 0.0, 0.0, -1.0, 0.6, 0.8]);
    // Dimension 0 over the 7 contributing steps: 0,1,2,3,4,5,6 -> mean 3, population var 4.
    // Dimension 1 is constant -> std 0 < 1e-6 -> 1.0. The short trajectory's 100s are excluded.
    assert_eq!(m.sigma(), &[2.0, 1.0]);
    let s = m.summary();
    assert_eq!(
        (
            s.entries,
            s.trajectories,
            s.views,
            s.dim,
            s.chunk_steps,
            s.action_dim
        ),
        (5, 2, 1, 2, 2, 2)
    );
}

#[test]
fn f16_storage_rounds_the_normalised_vectors() {
    let m = hand_memory(Dtype::F16);
    let ViewRows::F16(rows) = m.block(0, 0) else {
        panic!()
    };
    let want: Vec<f16> = [0.6f64, 0.8, 0.0, 1.0, -1.0, 0.0, 0.0, -1.0, 0.6, 0.8]
        .iter()
        .map(|x| f16::from_f64(*x))
        .collect();
    assert_eq!(rows, want.as_slice());
    let mut row = [0f64; 2];
    m.embedding_f64(4, 0, &mut row);
    assert_eq!(
        row,
        [f16::from_f64(0.6).to_f64(), f16::from_f64(0.8).to_f64()]
    );
}

#[test]
fn save_open_round_trip_and_file_build_agree() {
    let dir = tempfile::tempdir().unwrap();
    let spec = Spec {
        trajectories: 5,
        steps: 40,
        jitter: 9,
        dim: 20,
        ..Spec::default()
    };
    let mut ts = synthetic::trajectories(&spec);
    ts[2].meta = TrajectoryMeta {
        task: Some("towel".into()),
        source: Some(Source::Intervention),
        success: Some(true),
    };
    for dtype in [Dtype::F32, Dtype::F16] {
        let o = BuildOptions {
            chunk_steps: 7,
            dtype,
            shard_entries: Some(33),
            compact: false,
        };
        let heap = Memory::build(&ts, o).unwrap();
        let p = dir.path().join(format!("heap-{dtype}.aimem"));
        heap.save(&p).unwrap();
        let loaded = Memory::open(&p).unwrap();
        assert_eq!(loaded.storage.bytes(), heap.storage.bytes());
        assert_eq!(loaded.trajectories(), heap.trajectories());
        assert_eq!(loaded.trajectories()[2].meta.task.as_deref(), Some("towel"));
        assert_eq!(
            loaded.task_ranges("towel"),
            vec![heap.trajectories()[2].entry_range()]
        );
        // The file build, from files, writes the same bytes.
        let mut files = Vec::new();
        for t in &ts {
            let f = dir.path().join(format!("{}.safetensors", t.name));
            t.save(&f, false).unwrap();
            files.push(f);
        }
        let out = dir.path().join(format!("file-{dtype}.aimem"));
        let mut calls = 0;
        let summary = Memory::build_file(&files, o, &out, &mut |_| calls += 1).unwrap();
        assert_eq!(calls, files.len());
        assert_eq!(summary.entries, heap.len() as u64);
        assert_eq!(std::fs::read(&out).unwrap(), heap.storage.bytes());
    }
}

#[test]
fn append_equals_a_full_build_byte_for_byte() {
    let spec = Spec {
        trajectories: 7,
        steps: 30,
        jitter: 12,
        dim: 16,
        ..Spec::default()
    };
    let ts = synthetic::trajectories(&spec);
    for dtype in [Dtype::F32, Dtype::F16] {
        let o = BuildOptions {
            chunk_steps: 4,
            dtype,
            shard_entries: Some(37),
            compact: false,
        };
        let full = Memory::build(&ts, o).unwrap();
        let first = Memory::build(&ts[..3], o).unwrap();
        let grown = first.append(&ts[3..]).unwrap();
        assert_eq!(grown.storage.bytes(), full.storage.bytes(), "{dtype}");
        // And through files, replacing the memory's own file.
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.aimem");
        first.save(&p).unwrap();
        let mut files = Vec::new();
        for t in &ts[3..] {
            let f = dir.path().join(format!("{}.safetensors", t.name));
            t.save(&f, false).unwrap();
            files.push(f);
        }
        let opened = Memory::open(&p).unwrap();
        opened.append_file(&files, &p, &mut |_| {}).unwrap();
        drop(opened);
        assert_eq!(std::fs::read(&p).unwrap(), full.storage.bytes());
    }
}

/// The compact tier: every row's codes reproduce the stored row within its recorded error
/// (checked against the f64 row, the error norm recomputed here), the tier survives save,
/// open and append (byte for byte equal to a full build), a flipped bit in it is named, and
/// a version 1 file (today's files before the bump) still opens, while unknown flags do not.
#[test]
fn the_compact_tier_round_trips_and_version_1_files_open() {
    let spec = Spec {
        trajectories: 7,
        steps: 30,
        jitter: 12,
        dim: 16,
        ..Spec::default()
    };
    let ts = synthetic::trajectories(&spec);
    for dtype in [Dtype::F32, Dtype::F16] {
        let o = BuildOptions {
            chunk_steps: 4,
            dtype,
            shard_entries: Some(37),
            compact: true,
        };
        let full = Memory::build(&ts, o).unwrap();
        assert!(full.has_compact() && full.summary().compact);
        let width = crate::compact::padded_dim(16);
        let mut x = vec![0f64; 16];
        for e in 0..full.len() as u32 {
            let (shard, row) = (e as usize / 37, e as usize % 37);
            for v in 0..full.views() {
                full.embedding_f64(e, v, &mut x);
                let t = full.compact_block(shard, v).unwrap();
                let codes = &t.codes[row * width..(row + 1) * width];
                let rec = t.records[row];
                assert!(codes[16..].iter().all(|&c| c == 0), "padding");
                let err = x
                    .iter()
                    .zip(codes)
                    .map(|(a, &q)| (a - rec.scale as f64 * q as f64).powi(2))
                    .sum::<f64>()
                    .sqrt();
                let norm = x.iter().map(|a| a * a).sum::<f64>().sqrt();
                assert!(
                    err <= rec.err as f64 && (rec.err as f64) < err + 1e-6,
                    "{e} {v}"
                );
                assert!(norm <= rec.norm as f64 && (rec.norm as f64) < norm + 1e-6);
                // Codes span the range: the largest component maps to +-127.
                assert_eq!(codes.iter().map(|c| c.unsigned_abs()).max(), Some(127));
                assert_eq!(rec.code_sum, codes.iter().map(|&c| c as i32).sum::<i32>());
                // Eight bits: the error is a small part of the row.
                assert!(err < 0.02, "{err}");
            }
        }
        let first = Memory::build(&ts[..3], o).unwrap();
        let grown = first.append(&ts[3..]).unwrap();
        assert_eq!(grown.storage.bytes(), full.storage.bytes(), "{dtype}");
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.aimem");
        full.save(&p).unwrap();
        let opened = Memory::open(&p).unwrap();
        assert!(opened.has_compact());
        assert_eq!(opened.storage.bytes(), full.storage.bytes());
        // A flipped bit in the tier (shard 1, view 2) is found and named.
        let l = full.layout.clone();
        let at = l.compact_blocks[l.views + 2].0 as usize + 3;
        let e = corrupt_and_open(full.storage.bytes(), |b| b[at] ^= 1);
        assert!(
            matches!(&e, MemoryError::Checksum { section, .. } if section == "compact block (shard 1, view 2)"),
            "{e}"
        );
    }
    // Version 1: the same file without the tier, as the previous build wrote it.
    let plain = Memory::build(
        &ts,
        BuildOptions {
            chunk_steps: 4,
            dtype: Dtype::F16,
            shard_entries: Some(37),
            compact: false,
        },
    )
    .unwrap();
    assert!(!plain.has_compact() && plain.compact_block(0, 0).is_none());
    let rewrite = |version: u32, flags: u32| {
        let mut b = plain.storage.bytes().to_vec();
        let mut h: RawHeader = bytemuck::pod_read_unaligned(&b[..HEADER_SIZE]);
        h.version = version;
        h.flags = flags;
        h.header_xxh3 = h.checksum();
        b[..HEADER_SIZE].copy_from_slice(bytemuck::bytes_of(&h));
        b
    };
    let v1 = Memory::from_bytes(&rewrite(1, 0)).unwrap();
    assert_eq!(v1.len(), plain.len());
    assert!(!v1.has_compact());
    for s in 0..v1.shards() {
        assert_eq!(v1.block(s, 1).bytes(), plain.block(s, 1).bytes());
    }
    for (version, flags) in [(1, 1), (2, 4)] {
        let e = Memory::from_bytes(&rewrite(version, flags)).unwrap_err();
        assert!(
            e.to_string().contains("unknown header flags"),
            "v{version} flags {flags}: {e}"
        );
    }
    // The flag without the tier's bytes: the sizes no longer fit the file.
    let e = Memory::from_bytes(&rewrite(2, 1)).unwrap_err();
    assert!(matches!(e, MemoryError::Corrupted { .. }), "{e}");
}

fn corrupt_and_open(bytes: &[u8], edit: impl FnOnce(&mut Vec<u8>)) -> MemoryError {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("c.aimem");
    let mut b = bytes.to_vec();
    edit(&mut b);
    std::fs::write(&p, &b).unwrap();
    Memory::open(&p).unwrap_err()
}

#[test]
fn truncated_or_corrupted_files_are_refused() {
    let ts = synthetic::trajectories(&Spec {
        trajectories: 3,
        steps: 50,
        dim: 24,
        ..Spec::default()
    });
    let m = Memory::build(
        &ts,
        BuildOptions {
            chunk_steps: 5,
            dtype: Dtype::F32,
            shard_entries: Some(64),
            compact: false,
        },
    )
    .unwrap();
    let bytes = m.storage.bytes().to_vec();
    let l = m.layout.clone();
    let e = corrupt_and_open(&bytes, |b| b.truncate(b.len() - 1));
    assert!(matches!(e, MemoryError::Truncated { .. }), "{e}");
    assert!(e.to_string().contains("c.aimem"), "{e}");
    let e = corrupt_and_open(&bytes, |b| b.truncate(100));
    assert!(matches!(e, MemoryError::Truncated { .. }), "{e}");
    let e = corrupt_and_open(&bytes, |b| b.push(0));
    assert!(matches!(e, MemoryError::Truncated { .. }), "{e}");
    let e = corrupt_and_open(&bytes, |b| b[0] = b'X');
    assert!(matches!(e, MemoryError::BadMagic { .. }), "{e}");
    let e = corrupt_and_open(&bytes, |b| b[8] = 9);
    assert!(
        matches!(e, MemoryError::UnsupportedVersion { found: 9, .. }),
        "{e}"
    );
    let e = corrupt_and_open(&bytes, |b| b[40] ^= 1);
    assert!(
        matches!(&e, MemoryError::Checksum { section, .. } if section == "header"),
        "{e}"
    );
    let meta_at = l.data_end as usize + 10;
    let e = corrupt_and_open(&bytes, |b| b[meta_at] ^= 1);
    assert!(
        matches!(&e, MemoryError::Checksum { section, .. } if section == "metadata"),
        "{e}"
    );
    let sigma_at = l.sigma_offset as usize + 3;
    let e = corrupt_and_open(&bytes, |b| b[sigma_at] ^= 1);
    assert!(
        matches!(&e, MemoryError::Checksum { section, .. } if section == "sigma"),
        "{e}"
    );
    let act_at = l.actions_offset as usize + 17;
    let e = corrupt_and_open(&bytes, |b| b[act_at] ^= 1);
    assert!(
        matches!(&e, MemoryError::Checksum { section, .. } if section == "actions"),
        "{e}"
    );
    // A flipped bit in the last shard's second view.
    let blk = l.blocks.len() - 2;
    let emb_at = l.blocks[blk].0 as usize + 5;
    let e = corrupt_and_open(&bytes, |b| b[emb_at] ^= 0x10);
    let want = format!("embeddings block (shard {}, view 1)", blk / 3);
    assert!(
        matches!(&e, MemoryError::Checksum { section, .. } if *section == want),
        "{e}"
    );
    let e = Memory::open(Path::new("/nonexistent/m.aimem")).unwrap_err();
    assert!(matches!(e, MemoryError::Io { .. }));
}

#[test]
fn disagreeing_inputs_are_refused_and_nothing_is_written() {
    let dir = tempfile::tempdir().unwrap();
    let a = synthetic::trajectory(
        &Spec {
            dim: 8,
            ..Spec::default()
        },
        0,
    );
    let b = synthetic::trajectory(
        &Spec {
            dim: 9,
            ..Spec::default()
        },
        1,
    );
    let c = synthetic::trajectory(
        &Spec {
            action_dim: 3,
            dim: 8,
            ..Spec::default()
        },
        2,
    );
    let mut files = Vec::new();
    for (t, n) in [(&a, "a"), (&b, "b"), (&c, "c")] {
        let f = dir.path().join(format!("{n}.safetensors"));
        t.save(&f, false).unwrap();
        files.push(f);
    }
    let out = dir.path().join("out.aimem");
    let e = Memory::build_file(&files[..2], opts(3, Dtype::F32), &out, &mut |_| {}).unwrap_err();
    let msg = e.to_string();
    assert!(
        msg.contains("b.safetensors") && msg.contains("D = 9") && msg.contains("a.safetensors"),
        "{msg}"
    );
    let e = Memory::build_file(
        &[files[0].clone(), files[2].clone()],
        opts(3, Dtype::F32),
        &out,
        &mut |_| {},
    )
    .unwrap_err();
    assert!(e.to_string().contains("A = 3"), "{e}");
    // Nothing at all contributes.
    let e = Memory::build_file(&files[..1], opts(1000, Dtype::F32), &out, &mut |_| {}).unwrap_err();
    assert!(e.to_string().contains("no entries"), "{e}");
    // A bad value found only when the data is read (after the layout was planned).
    let bad = dir.path().join("nan.safetensors");
    let mut t = a.clone();
    t.embeddings[5] = f32::NAN;
    t.save(&bad, false).unwrap();
    let e = Memory::build_file(
        &[files[0].clone(), bad],
        opts(3, Dtype::F32),
        &out,
        &mut |_| {},
    )
    .unwrap_err();
    assert!(
        e.to_string().contains("nan.safetensors") && e.to_string().contains("non-finite"),
        "{e}"
    );
    let left: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| !n.ends_with(".safetensors"))
        .collect();
    assert!(left.is_empty(), "files left behind: {left:?}");
}

/// A header with a valid checksum and absurd sizes is refused from the file length alone, in
/// checked arithmetic, before any allocation sized by the header (issue 15, class 1).
#[test]
fn huge_sizes_with_a_valid_checksum_are_refused_before_allocating() {
    let ts = synthetic::trajectories(&Spec {
        trajectories: 2,
        steps: 30,
        dim: 8,
        ..Spec::default()
    });
    let m = Memory::build(
        &ts,
        BuildOptions {
            chunk_steps: 4,
            dtype: Dtype::F32,
            shard_entries: Some(16),
            compact: false,
        },
    )
    .unwrap();
    let bytes = m.storage.bytes().to_vec();
    fn edit(f: &dyn Fn(&mut RawHeader)) -> impl FnOnce(&mut Vec<u8>) + '_ {
        move |b: &mut Vec<u8>| {
            let mut h: RawHeader = bytemuck::pod_read_unaligned(&b[..HEADER_SIZE]);
            f(&mut h);
            h.header_xxh3 = h.checksum();
            b[..HEADER_SIZE].copy_from_slice(bytemuck::bytes_of(&h));
        }
    }
    type Edit<'a> = (&'a str, &'a dyn Fn(&mut RawHeader));
    let cases: [Edit; 7] = [
        ("views", &|h| h.views = u32::MAX),
        ("entries", &|h| h.n_entries = u64::MAX),
        ("entries 2^40", &|h| h.n_entries = 1 << 40),
        ("rows", &|h| h.n_action_rows = u64::MAX / 3),
        ("dim", &|h| h.dim = u32::MAX),
        ("shard", &|h| {
            h.shard_entries = 1;
            h.n_entries = 1 << 36
        }),
        ("trajectories", &|h| h.n_trajectories = u64::MAX),
    ];
    for (what, f) in cases {
        let start = std::time::Instant::now();
        let e = corrupt_and_open(&bytes, edit(f));
        assert!(matches!(e, MemoryError::Corrupted { .. }), "{what}: {e}");
        let text = e.to_string();
        assert!(
            text.contains("need") || text.contains("trajectories exceed"),
            "{what}: {text}"
        );
        assert!(text.contains("c.aimem"), "{text}");
        assert!(start.elapsed().as_secs() < 5, "{what} took too long");
    }
    // A directory is one clear error.
    let dir = tempfile::tempdir().unwrap();
    let e = Memory::open(dir.path()).unwrap_err().to_string();
    assert!(e.contains("is a directory, not a regular file"), "{e}");
}

proptest::proptest! {
    #![proptest_config(proptest::prelude::ProptestConfig::with_cases(64))]
    /// Structure-aware mutation of the header: any field set to any value, with the checksum
    /// made valid again, is refused or opens a consistent memory; never a panic or an abort.
    #[test]
    fn mutated_headers_never_panic(field in 0usize..16, value in proptest::prelude::any::<u64>(), small in proptest::prelude::any::<bool>()) {
        let ts = synthetic::trajectories(&Spec { trajectories: 2, steps: 12, dim: 4, ..Spec::default() });
        let m = Memory::build(&ts, BuildOptions { chunk_steps: 3, dtype: Dtype::F32, shard_entries: Some(8), compact: false }).unwrap();
        let mut b = m.storage.bytes().to_vec();
        let mut h: RawHeader = bytemuck::pod_read_unaligned(&b[..HEADER_SIZE]);
        let v = if small { value % 64 } else { value };
        match field {
            0 => h.views = v as u32,
            1 => h.dim = v as u32,
            2 => h.chunk_steps = v as u32,
            3 => h.action_dim = v as u32,
            4 => h.shard_entries = v as u32,
            5 => h.n_entries = v,
            6 => h.n_trajectories = v,
            7 => h.n_action_rows = v,
            8 => h.sigma_offset = v,
            9 => h.actions_offset = v,
            10 => h.embeddings_offset = v,
            11 => h.meta_offset = v,
            12 => h.meta_len = v,
            13 => h.dtype = v as u32,
            14 => h.file_len = v,
            _ => h.flags = v as u32,
        }
        h.header_xxh3 = h.checksum();
        b[..HEADER_SIZE].copy_from_slice(bytemuck::bytes_of(&h));
        let len = b.len();
        if let Ok(m2) = Memory::from_storage(Storage::Owned(bytemuck::cast_slice::<u8, u64>(&{ let mut v = b.clone(); v.resize(len.div_ceil(8) * 8, 0); v }).to_vec(), len), None, true) {
            proptest::prop_assert_eq!(m2.trajectories.len(), m.trajectories.len());
        }
    }
}

/// Outputs go through `fileio`: a directory or symlink at the output path is refused and left
/// alone, nothing is left behind, and the written file has the umask's mode, not 0600.
#[cfg(unix)]
#[test]
fn outputs_replace_only_regular_files_with_the_usual_mode() {
    use std::os::unix::fs::PermissionsExt;
    let ts = synthetic::trajectories(&Spec {
        trajectories: 2,
        steps: 12,
        dim: 4,
        ..Spec::default()
    });
    let m = Memory::build(&ts, opts(3, Dtype::F32)).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let sub = dir.path().join("sub");
    std::fs::create_dir(&sub).unwrap();
    let e = m.save(&sub).unwrap_err().to_string();
    assert!(
        e.contains("is a directory, not a regular file; refusing"),
        "{e}"
    );
    let target = dir.path().join("real.aimem");
    std::fs::write(&target, b"keep").unwrap();
    let link = dir.path().join("link.aimem");
    std::os::unix::fs::symlink(&target, &link).unwrap();
    let e = m.save(&link).unwrap_err().to_string();
    assert!(e.contains("is a symbolic link"), "{e}");
    assert_eq!(std::fs::read(&target).unwrap(), b"keep");
    let out = dir.path().join("m.aimem");
    m.save(&out).unwrap();
    let mode = std::fs::metadata(&out).unwrap().permissions().mode() & 0o777;
    // The mode a plain `open(O_CREAT, 0666)` gets under this process's umask.
    let probe = dir.path().join("probe");
    {
        use std::os::unix::fs::OpenOptionsExt;
        std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .mode(0o666)
            .open(&probe)
            .unwrap();
    }
    let umask_mode = std::fs::metadata(&probe).unwrap().permissions().mode() & 0o777;
    std::fs::remove_file(&probe).unwrap();
    assert_eq!(mode, umask_mode, "the umask's mode, not tempfile's 0600");
    let mut names: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    names.sort();
    assert_eq!(names, ["link.aimem", "m.aimem", "real.aimem", "sub"]);
}
