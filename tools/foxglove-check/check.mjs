#!/usr/bin/env node
// Decode every message of MCAP files the way Foxglove does: @mcap/core's indexed reader (with the
// zstd/lz4 handlers of @mcap/support), each schema parsed by @foxglove/rosmsg and each message
// deserialized by @foxglove/rosmsg2-serialization. Prints one JSON object per file on stdout:
// {file, messages, topics: {topic: {schema, encoding, count, first}}, errors: [...]}; exits 1 if any
// message failed to decode, or if the count differs from the file's statistics.
//
//   node check.mjs FILE.mcap [...]
import { open } from "node:fs/promises";

import { parse } from "@foxglove/rosmsg";
import { MessageReader } from "@foxglove/rosmsg2-serialization";
import { McapIndexedReader } from "@mcap/core";
import { loadDecompressHandlers } from "@mcap/support";

/** An IReadable over a file handle. */
function fileReadable(handle, size) {
  return {
    size: async () => BigInt(size),
    read: async (offset, length) => {
      const buffer = new Uint8Array(Number(length));
      const { bytesRead } = await handle.read(buffer, 0, Number(length), Number(offset));
      if (bytesRead !== Number(length)) {
        throw new Error(`short read at ${offset}: ${bytesRead} of ${length} bytes`);
      }
      return buffer;
    },
  };
}

/** JSON-able copy of a decoded message: bigints as numbers, long byte arrays as their length. */
function plain(value) {
  if (typeof value === "bigint") return Number(value);
  if (ArrayBuffer.isView(value)) {
    return value.length > 64 ? { bytes: value.length } : Array.from(value, plain);
  }
  if (Array.isArray(value)) return value.map(plain);
  if (value && typeof value === "object") {
    return Object.fromEntries(Object.entries(value).map(([k, v]) => [k, plain(v)]));
  }
  return value;
}

async function checkFile(path, decompressHandlers) {
  const handle = await open(path, "r");
  const out = { file: path, messages: 0, topics: {}, errors: [] };
  try {
    const { size } = await handle.stat();
    const reader = await McapIndexedReader.Initialize({ readable: fileReadable(handle, size), decompressHandlers });
    const readers = new Map();
    for (const [id, channel] of reader.channelsById) {
      const schema = reader.schemasById.get(channel.schemaId);
      out.topics[channel.topic] = { schema: schema?.name ?? null, encoding: channel.messageEncoding, count: 0 };
      if (!schema || channel.messageEncoding !== "cdr" || schema.encoding !== "ros2msg") {
        out.errors.push(`${channel.topic}: not a ROS 2 CDR channel (${channel.messageEncoding}, ${schema?.encoding})`);
        continue;
      }
      const text = new TextDecoder().decode(schema.data);
      readers.set(id, new MessageReader(parse(text, { ros2: true })));
    }
    for await (const message of reader.readMessages({ validateCrcs: true })) {
      const channel = reader.channelsById.get(message.channelId);
      const entry = out.topics[channel.topic];
      const messageReader = readers.get(message.channelId);
      if (!messageReader) continue;
      try {
        const decoded = messageReader.readMessage(message.data);
        if (entry.count === 0) entry.first = plain(decoded);
        entry.count += 1;
        out.messages += 1;
      } catch (error) {
        out.errors.push(`${channel.topic} at ${message.logTime}: ${error.message}`);
      }
    }
    const counts = reader.statistics?.channelMessageCounts;
    if (!counts) {
      out.errors.push("no statistics record: cannot check that every message was read");
    } else {
      for (const [id, n] of counts) {
        const topic = reader.channelsById.get(id).topic;
        if (BigInt(out.topics[topic].count) !== n) {
          out.errors.push(`${topic}: decoded ${out.topics[topic].count} of ${n} messages`);
        }
      }
    }
  } catch (error) {
    out.errors.push(`cannot read the file: ${error.message}`);
  } finally {
    await handle.close();
  }
  return out;
}

const files = process.argv.slice(2);
if (files.length === 0) {
  console.error("usage: node check.mjs FILE.mcap [...]");
  process.exit(2);
}
const decompressHandlers = await loadDecompressHandlers();
let failed = false;
for (const file of files) {
  const result = await checkFile(file, decompressHandlers);
  failed ||= result.errors.length > 0;
  console.log(JSON.stringify(result));
}
process.exit(failed ? 1 : 0);
