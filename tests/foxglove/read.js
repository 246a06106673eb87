// Opens an MCAP file the way the Foxglove app does (@mcap/core McapIndexedReader over the
// summary and message indexes) and decodes every protobuf channel with protobufjs from the
// stored FileDescriptorSet. Prints message counts per topic, attachments and metadata as JSON.
// Usage: node read.js FILE.mcap
const { McapIndexedReader } = require("@mcap/core");
const { FileHandleReadable } = require("@mcap/nodejs");
const { loadDecompressHandlers } = require("@mcap/support");
const protobuf = require("protobufjs");
const descriptor = require("protobufjs/ext/descriptor");
const fs = require("fs/promises");

(async () => {
  const handle = await fs.open(process.argv[2], "r");
  const decompressHandlers = await loadDecompressHandlers();
  const reader = await McapIndexedReader.Initialize({
    readable: new FileHandleReadable(handle),
    decompressHandlers,
  });
  const types = new Map();
  for (const [id, schema] of reader.schemasById) {
    const set = descriptor.FileDescriptorSet.decode(schema.data);
    const root = protobuf.Root.fromDescriptor(set);
    types.set(id, root.lookupType(schema.name));
  }
  const counts = {};
  let first = {};
  for await (const message of reader.readMessages()) {
    const channel = reader.channelsById.get(message.channelId);
    const decoded = types.get(channel.schemaId).decode(message.data);
    counts[channel.topic] = (counts[channel.topic] || 0) + 1;
    if (!(channel.topic in first)) first[channel.topic] = decoded;
  }
  console.log(JSON.stringify({
    counts,
    attachments: reader.attachmentIndexes.length,
    metadata: reader.metadataIndexes.map((m) => m.name),
    sceneEntity: first["/arm/scene"] && first["/arm/scene"].entities[0].id,
    firstTau: first["/controller/command"] && first["/controller/command"].tau,
  }));
  await handle.close();
})().catch((e) => { console.error(e); process.exit(1); });
