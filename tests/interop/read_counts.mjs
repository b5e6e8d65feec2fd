// Open an MCAP file with @mcap/core's McapIndexedReader (the reader Foxglove uses) and print,
// as one JSON line: message counts per topic (from reading every message in log-time order),
// the statistics' count, the schema names, and the metadata and attachment names.
// Usage: node read_counts.mjs FILE.mcap   (exit 1 with the reader's error on stderr)
import { open } from "node:fs/promises";
import { McapIndexedReader } from "@mcap/core";
import { decompress } from "fzstd";

const path = process.argv[2];
const handle = await open(path, "r");
const readable = {
  size: async () => BigInt((await handle.stat()).size),
  read: async (offset, length) => {
    const buffer = new Uint8Array(Number(length));
    const { bytesRead } = await handle.read(buffer, 0, Number(length), Number(offset));
    if (bytesRead !== Number(length)) throw new Error(`short read at ${offset}`);
    return buffer;
  },
};
try {
  const reader = await McapIndexedReader.Initialize({
    readable,
    decompressHandlers: { zstd: (data, size) => decompress(data, new Uint8Array(Number(size))) },
  });
  const topics = {};
  let messages = 0;
  let last = -1n;
  let ordered = true;
  for await (const message of reader.readMessages()) {
    const topic = reader.channelsById.get(message.channelId).topic;
    topics[topic] = (topics[topic] ?? 0) + 1;
    messages += 1;
    if (message.logTime < last) ordered = false;
    last = message.logTime;
  }
  const metadata = [];
  for await (const record of reader.readMetadata()) metadata.push(record.name);
  const attachments = [];
  for await (const record of reader.readAttachments()) attachments.push(record.name);
  const schemas = [...reader.schemasById.values()].map((s) => s.name).sort();
  const statistics = reader.statistics ? Number(reader.statistics.messageCount) : null;
  const chunks = reader.chunkIndexes.length;
  console.log(
    JSON.stringify({ messages, topics, statistics, schemas, metadata, attachments, chunks, ordered }),
  );
} catch (error) {
  console.error(`${path}: ${error.message}`);
  process.exitCode = 1;
} finally {
  await handle.close();
}
