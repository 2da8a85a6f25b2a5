#!/usr/bin/env python3
"""Reads an AutoIntervene recording with the PyPI `mcap` package (independent of the Rust
reader) and prints one JSON summary:

  profile, library           the MCAP header
  channels                   {topic: {count, schema, schema_encoding, message_encoding}}
                             counted by iterating every message (CRCs validated)
  statistics                 {topic: count} from the file's Statistics record
  metadata                   {name: {key: value}}
  invalid                    JSON messages that fail their channel's JSON Schema (must be [])
  images                     {topic: {count, width, height, frame_ids, formats, first_mean}}:
                             every foxglove.CompressedImage decoded by mcap-protobuf-support
                             from the file's own protobuf schema, its JPEG opened by Pillow;
                             first_mean is the per-channel mean of the first image
  frames_index_match         every /frames entry matches its images' sizes
  episode_end                the decoded /episode/end message

usage: read_recording.py RECORDING.mcap
"""
import io
import json
import sys

import jsonschema
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from PIL import Image


def main(path):
    out = {"channels": {}, "metadata": {}, "invalid": [], "images": {}}
    validators = {}
    frames_index = []
    images_by_topic = {}
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        header = reader.get_header()
        out["profile"], out["library"] = header.profile, header.library
        summary = reader.get_summary()
        stats = summary.statistics
        out["statistics"] = {
            summary.channels[cid].topic: n for cid, n in stats.channel_message_counts.items()
        }
        for ch in summary.channels.values():
            schema = summary.schemas.get(ch.schema_id)
            out["channels"][ch.topic] = {
                "count": 0,
                "schema": schema.name if schema else None,
                "schema_encoding": schema.encoding if schema else None,
                "message_encoding": ch.message_encoding,
            }
            if ch.message_encoding == "json":
                validators[ch.id] = jsonschema.Draft202012Validator(json.loads(schema.data))
        for m in reader.iter_metadata():
            out["metadata"][m.name] = dict(m.metadata)
        protobuf = DecoderFactory()
        decoders = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            entry = out["channels"][channel.topic]
            entry["count"] += 1
            if channel.message_encoding == "json":
                value = json.loads(message.data)
                errors = [e.message for e in validators[channel.id].iter_errors(value)]
                if errors:
                    out["invalid"].append({"topic": channel.topic, "errors": errors[:3]})
                if channel.topic == "/frames":
                    frames_index.append(value)
                if channel.topic == "/episode/end":
                    out["episode_end"] = value
            elif schema.name == "foxglove.CompressedImage":
                if channel.id not in decoders:
                    decoders[channel.id] = protobuf.decoder_for(channel.message_encoding, schema)
                decoded = decoders[channel.id](message.data)
                img = Image.open(io.BytesIO(decoded.data))
                img.load()
                im = out["images"].setdefault(
                    channel.topic,
                    {"count": 0, "sizes": set(), "frame_ids": set(), "formats": set()},
                )
                im["count"] += 1
                im["sizes"].add(img.size)
                im["frame_ids"].add(decoded.frame_id)
                im["formats"].add(decoded.format)
                images_by_topic.setdefault(channel.topic, []).append(
                    (img.size, decoded.timestamp.seconds * 10**9 + decoded.timestamp.nanos)
                )
                if im["count"] == 1:
                    rgb = img.convert("RGB")
                    bands = rgb.split()
                    n = rgb.size[0] * rgb.size[1]
                    im["first_mean"] = [sum(b.getdata()) / n for b in bands]
    match = True
    for k, entry in enumerate(frames_index):
        for fr in entry["frames"]:
            imgs = images_by_topic.get("/camera/" + fr["camera"], [])
            if k >= len(imgs):
                match = False
                continue
            size, t_ns = imgs[k]
            if size != (fr["width"], fr["height"]) or abs(t_ns - round(fr["time"] * 1e9)) > 1000:
                match = False
    out["frames_index_match"] = match
    for im in out["images"].values():
        im["sizes"] = sorted(im["sizes"])
        im["frame_ids"] = sorted(im["frame_ids"])
        im["formats"] = sorted(im["formats"])
    json.dump(out, sys.stdout)
    print()


if __name__ == "__main__":
    main(sys.argv[1])
