#!/usr/bin/env python3
"""Reads a gecko MCAP recording with the Python `mcap` package (not gecko's reader) and
prints what tests/record.rs checks, as one JSON object:

  {"library": ..., "profile": ..., "metadata": {name: {...}},
   "channels": {topic: {"message_encoding", "schema_name", "schema_encoding",
                        "schema_properties", "schema_required", "count", "summary_count",
                        "log_time_increasing", "first_log_time", "last_log_time",
                        "publish_not_after_log" }},
   "state": [the /state messages at the indexes asked for, decoded]}

Usage: mcap_check.py FILE [INDEX ...]
"""
import json
import sys

from mcap.reader import make_reader


def main():
    path = sys.argv[1]
    wanted = [int(a) for a in sys.argv[2:]]
    out = {"channels": {}, "state": [], "metadata": {}}
    with open(path, "rb") as f:
        reader = make_reader(f)
        header = reader.get_header()
        out["library"] = header.library
        out["profile"] = header.profile
        summary = reader.get_summary()
        for m in reader.iter_metadata():
            out["metadata"][m.name] = dict(m.metadata)
        counts = summary.statistics.channel_message_counts if summary.statistics else {}
        for cid, ch in summary.channels.items():
            schema = summary.schemas[ch.schema_id]
            body = json.loads(schema.data)
            out["channels"][ch.topic] = {
                "message_encoding": ch.message_encoding,
                "schema_name": schema.name,
                "schema_encoding": schema.encoding,
                "schema_properties": sorted(body.get("properties", {}).keys()),
                "schema_required": sorted(body.get("required", [])),
                "summary_count": counts.get(cid, 0),
                "count": 0,
                "log_time_increasing": True,
                "first_log_time": None,
                "last_log_time": None,
                "all_fields_present": True,
            }
        state_index = 0
        # File order (not re-sorted by log time): each channel's messages as written.
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            c = out["channels"][channel.topic]
            c["count"] += 1
            if c["last_log_time"] is not None and message.log_time <= c["last_log_time"]:
                c["log_time_increasing"] = False
            if c["first_log_time"] is None:
                c["first_log_time"] = message.log_time
            c["last_log_time"] = message.log_time
            decoded = json.loads(message.data)
            if sorted(decoded.keys()) != c["schema_required"]:
                c["all_fields_present"] = False
            if channel.topic == "/state":
                if state_index in wanted:
                    out["state"].append(
                        {"index": state_index, "log_time": message.log_time,
                         "publish_time": message.publish_time, "message": decoded})
                state_index += 1
    print(json.dumps(out))


if __name__ == "__main__":
    main()
