//! A recording read back with the PyPI `mcap` package (`read_recording.py`): channels,
//! schemas and message counts against the writer's tally and the episode's own stats, every
//! JSON message against its channel's JSON Schema, every image through Foxglove's protobuf
//! schema and Pillow.

use runtime::record::{Record, RecordSink};
use runtime::recording::synthetic::SyntheticEpisode;
use runtime::recording::{McapSink, WriterOptions};

#[test]
fn python_mcap_reads_the_recording_with_the_loops_tally() {
    let dir = tempfile::tempdir().unwrap();
    let ep = SyntheticEpisode::rollout();
    let (records, stats) = ep.records();
    let mut sink = McapSink::new(dir.path(), "run", WriterOptions::default()).unwrap();
    for r in &records {
        sink.write(r).unwrap();
    }
    sink.close().unwrap();
    let path = sink.path_of(0);
    let tally = sink.finished()[0].counts.clone();
    let out = integration_tests::run_ok(
        integration_tests::python()
            .arg(integration_tests::root().join("runtime/tests/read_recording.py"))
            .arg(&path),
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["profile"], "autointervene");
    assert_eq!(v["invalid"], serde_json::json!([]), "schema violations");
    assert_eq!(v["frames_index_match"], true);
    let count = |t: &str| {
        v["channels"][t]["count"]
            .as_u64()
            .unwrap_or_else(|| panic!("{t}"))
    };
    // Python's counts = the writer's tally, channel for channel (and the Statistics record).
    let channels = v["channels"].as_object().unwrap();
    assert_eq!(channels.len(), tally.len());
    for (topic, n) in &tally {
        assert_eq!(count(topic), *n, "{topic}");
        assert_eq!(
            v["statistics"][topic].as_u64().unwrap_or(0),
            *n,
            "{topic} statistics"
        );
    }
    // ... and the loop's own tally (EpisodeStats), independently of the writer.
    assert_eq!(count("/step"), stats.steps);
    assert_eq!(count("/command"), stats.cycles);
    assert_eq!(count("/proposal"), stats.proposals);
    assert_eq!(count("/evaluation"), stats.evaluations);
    assert_eq!(count("/fault"), stats.faults);
    assert_eq!(count("/frames"), stats.steps);
    assert_eq!(count("/episode/start"), 1);
    assert_eq!(count("/episode/end"), 1);
    assert_eq!(v["episode_end"]["stats"]["steps"], stats.steps);
    let n = |f: fn(&Record) -> bool| records.iter().filter(|r| f(r)).count() as u64;
    assert_eq!(
        count("/authority"),
        n(|r| matches!(r, Record::Authority(_)))
    );
    assert_eq!(count("/operator"), n(|r| matches!(r, Record::Operator(_))));
    assert_eq!(count("/world"), n(|r| matches!(r, Record::World(_))));
    for (c, name) in ep.cameras.iter().enumerate() {
        let t = format!("/camera/{name}");
        let ch = &v["channels"][&t];
        assert_eq!(ch["schema"], "foxglove.CompressedImage");
        assert_eq!(ch["schema_encoding"], "protobuf");
        assert_eq!(ch["message_encoding"], "protobuf");
        let im = &v["images"][&t];
        assert_eq!(im["count"].as_u64().unwrap(), stats.steps);
        assert_eq!(im["sizes"], serde_json::json!([[ep.width, ep.height]]));
        assert_eq!(im["frame_ids"], serde_json::json!([name]));
        assert_eq!(im["formats"], serde_json::json!(["jpeg"]));
        // The first image's channel means, decoded by Pillow, against the frame written.
        let f = ep.frame(c, 0, std::time::Duration::ZERO);
        for k in 0..3 {
            let want = f
                .rgb
                .iter()
                .skip(k)
                .step_by(3)
                .map(|&x| x as f64)
                .sum::<f64>()
                / (ep.width * ep.height) as f64;
            let got = im["first_mean"][k].as_f64().unwrap();
            assert!((got - want).abs() < 2.0, "{t} channel {k}: {got} vs {want}");
        }
    }
    for t in [
        "/step",
        "/command",
        "/proposal",
        "/evaluation",
        "/episode/start",
    ] {
        assert_eq!(v["channels"][t]["schema_encoding"], "jsonschema", "{t}");
        assert_eq!(v["channels"][t]["message_encoding"], "json", "{t}");
    }
    assert_eq!(v["metadata"]["episode"]["task"], "fold");
    assert_eq!(v["metadata"]["episode"]["success"], "true");
    assert_eq!(v["metadata"]["episode"]["policy"], "packages/act");
    assert_eq!(v["metadata"]["autointervene"]["format_version"], "1");
}
