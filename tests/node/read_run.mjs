#!/usr/bin/env node
// An independent, non-Python reader of evalharness run files (MCAP), for the test suite.
//
//   node tests/node/read_run.mjs FILE...
//
// Prints one JSON object per file (JSON lines) on stdout, in argument order. Exit status 0 when
// every file was read and passed every check; otherwise 1, with one message per failed file on
// stderr (the failed file's stdout line is {"path": ..., "error": ...}). Usage errors exit 2.
//
// Each file is read three ways, and they must agree:
//   * McapIndexedReader (@mcap/core) over a file-handle IReadable: summary, statistics,
//     metadata, attachments and messages through the indexes;
//   * McapStreamReader (@mcap/core, validateCrcs: true) over the whole file, in file order;
//   * a walk of the top-level records written here, which finds the DataEnd offset and checks
//     the summary, data section, chunk and attachment CRCs with a CRC-32 computed here (not the
//     library's).
// It relies only on: the trial topic /evalharness/trial (json messages, jsonschema schema), the
// trial message fields key {suite, task, episode, trial}, repeat, scene_seed, noise_seed, status,
// success, and the `json` entry of the `evalharness.run` metadata (schema_version,
// suite.n_trials). Seeds are taken losslessly from the message's raw JSON text: a bare integer
// (schema version 1, up to 2^63, beyond what JSON.parse keeps exactly) or a string of decimal
// digits (schema version 2).

import { createReadStream } from "node:fs";
import { open, readFile } from "node:fs/promises";
import process from "node:process";

import { McapIndexedReader, McapStreamReader } from "@mcap/core";

const TRIAL_TOPIC = "/evalharness/trial";
const RUN_METADATA = "evalharness.run";
const MAGIC = Uint8Array.from([0x89, 0x4d, 0x43, 0x41, 0x50, 0x30, 0x0d, 0x0a]); // \x89MCAP0\r\n
const OP = { HEADER: 0x01, FOOTER: 0x02, CHUNK: 0x06, ATTACHMENT: 0x09, DATA_END: 0x0f };
const FOOTER_RECORD_LENGTH = 1 + 8 + 8 + 8 + 4; // opcode, length, summary_start, summary_offset_start, crc

class ReadError extends Error {}

function fail(message) {
  throw new ReadError(message);
}

// ---- CRC-32 (IEEE 802.3, as zlib and the MCAP spec), written here to be independent of the
// library's own implementation.
const CRC_TABLE = (() => {
  const table = new Uint32Array(256);
  for (let n = 0; n < 256; n++) {
    let c = n;
    for (let k = 0; k < 8; k++) {
      c = c & 1 ? 0xedb88320 ^ (c >>> 1) : c >>> 1;
    }
    table[n] = c >>> 0;
  }
  return table;
})();

function crc32(bytes) {
  let c = 0xffffffff;
  for (let i = 0; i < bytes.length; i++) {
    c = CRC_TABLE[(c ^ bytes[i]) & 0xff] ^ (c >>> 8);
  }
  return (c ^ 0xffffffff) >>> 0;
}

// ---- A file-handle based IReadable for McapIndexedReader.
class FileHandleReadable {
  constructor(handle, size) {
    this.handle = handle;
    this.fileSize = BigInt(size);
  }

  async size() {
    return this.fileSize;
  }

  async read(offset, size) {
    if (offset < 0n || size < 0n || offset + size > this.fileSize) {
      throw new Error(`read of ${size} bytes at ${offset} is outside the file (${this.fileSize} bytes)`);
    }
    const buffer = new Uint8Array(Number(size)); // a fresh buffer per read: callers may keep it
    let done = 0;
    while (done < buffer.length) {
      const { bytesRead } = await this.handle.read(buffer, done, buffer.length - done, Number(offset) + done);
      if (bytesRead === 0) {
        throw new Error(`unexpected end of file reading ${size} bytes at ${offset}`);
      }
      done += bytesRead;
    }
    return buffer;
  }
}

// ---- The top-level record walk (spec-level, little endian).
class Cursor {
  constructor(bytes, offset, end) {
    this.bytes = bytes;
    this.view = new DataView(bytes.buffer, bytes.byteOffset, bytes.byteLength);
    this.offset = offset;
    this.end = end;
  }

  need(n, what) {
    if (this.offset + n > this.end) {
      fail(`truncated ${what} at offset ${this.offset}`);
    }
  }

  u32(what) {
    this.need(4, what);
    const v = this.view.getUint32(this.offset, true);
    this.offset += 4;
    return v;
  }

  u64(what) {
    this.need(8, what);
    const v = this.view.getBigUint64(this.offset, true);
    this.offset += 8;
    return v;
  }

  bytesOf(n, what) {
    if (n > BigInt(this.end - this.offset)) {
      fail(`truncated ${what} at offset ${this.offset}`);
    }
    const out = this.bytes.subarray(this.offset, this.offset + Number(n));
    this.offset += Number(n);
    return out;
  }

  string(what) {
    const n = this.u32(what);
    return new TextDecoder("utf-8", { fatal: true }).decode(this.bytesOf(BigInt(n), what));
  }
}

function walkTopLevel(bytes) {
  if (bytes.length < MAGIC.length * 2 + FOOTER_RECORD_LENGTH) {
    fail(`file too small (${bytes.length} bytes)`);
  }
  for (let i = 0; i < MAGIC.length; i++) {
    if (bytes[i] !== MAGIC[i] || bytes[bytes.length - MAGIC.length + i] !== MAGIC[i]) {
      fail("missing MCAP magic at the start or the end of the file");
    }
  }
  const end = bytes.length - MAGIC.length;
  const cur = new Cursor(bytes, MAGIC.length, end);
  const chunks = [];
  const attachments = [];
  let dataEnd;
  let footer;
  let first = true;
  while (cur.offset < end) {
    const start = cur.offset;
    cur.need(9, "record prefix");
    const opcode = bytes[start];
    cur.offset += 1;
    const length = cur.u64("record length");
    if (length > BigInt(end - cur.offset)) {
      fail(`record (opcode 0x${opcode.toString(16)}) at offset ${start} runs past the end of the file`);
    }
    const contentStart = cur.offset;
    const contentEnd = contentStart + Number(length);
    const rec = new Cursor(bytes, contentStart, contentEnd);
    if (first && opcode !== OP.HEADER) {
      fail(`first record is opcode 0x${opcode.toString(16)}, not a Header`);
    }
    first = false;
    if (opcode === OP.CHUNK) {
      rec.u64("chunk message_start_time");
      rec.u64("chunk message_end_time");
      const uncompressedSize = rec.u64("chunk uncompressed_size");
      const crc = rec.u32("chunk uncompressed_crc");
      const compression = rec.string("chunk compression");
      const records = rec.bytesOf(rec.u64("chunk records length"), "chunk records");
      if (compression !== "") {
        fail(`chunk at offset ${start} is compressed (${compression}); this reader reads uncompressed files only`);
      }
      if (BigInt(records.length) !== uncompressedSize) {
        fail(`chunk at offset ${start}: uncompressed_size ${uncompressedSize} != ${records.length} record bytes`);
      }
      chunks.push({ offset: start, crc, ok: crc === 0 ? null : crc32(records) === crc });
    } else if (opcode === OP.ATTACHMENT) {
      rec.u64("attachment log_time");
      rec.u64("attachment create_time");
      const name = rec.string("attachment name");
      rec.string("attachment media_type");
      rec.bytesOf(rec.u64("attachment data length"), "attachment data");
      const covered = bytes.subarray(contentStart, rec.offset); // every field before the crc
      const crc = rec.u32("attachment crc");
      attachments.push({ offset: start, name, crc, ok: crc === 0 ? null : crc32(covered) === crc });
    } else if (opcode === OP.DATA_END) {
      if (dataEnd !== undefined) {
        fail(`second DataEnd record at offset ${start}`);
      }
      dataEnd = { offset: start, crc: rec.u32("data_section_crc") };
    } else if (opcode === OP.FOOTER) {
      footer = {
        offset: start,
        summaryStart: rec.u64("footer summary_start"),
        summaryOffsetStart: rec.u64("footer summary_offset_start"),
        summaryCrc: rec.u32("footer summary_crc"),
      };
      if (contentEnd !== end) {
        fail(`${end - contentEnd} bytes between the Footer and the closing magic`);
      }
    }
    cur.offset = contentEnd;
    if (footer) {
      break;
    }
  }
  if (!footer) {
    fail("no Footer record (the file was not closed)");
  }
  if (!dataEnd) {
    fail("no DataEnd record");
  }
  return { chunks, attachments, dataEnd, footer };
}

// ---- Losslessly take the raw text of the top-level values of a JSON object.
function topLevelRawValues(text) {
  let i = 0;
  const ws = () => {
    while (i < text.length && " \t\n\r".includes(text[i])) i++;
  };
  const skipString = () => {
    if (text[i] !== '"') fail(`expected a JSON string at ${i}`);
    i++;
    while (i < text.length && text[i] !== '"') {
      i += text[i] === "\\" ? 2 : 1;
    }
    if (i >= text.length) fail("unterminated JSON string");
    i++;
  };
  const skipValue = () => {
    ws();
    if (text[i] === '"') {
      skipString();
      return;
    }
    if (text[i] === "{" || text[i] === "[") {
      let depth = 0;
      while (i < text.length) {
        const c = text[i];
        if (c === '"') {
          skipString();
          continue;
        }
        if (c === "{" || c === "[") depth++;
        if (c === "}" || c === "]") depth--;
        i++;
        if (depth === 0) return;
      }
      fail("unterminated JSON object or array");
    }
    const start = i;
    while (i < text.length && !",}] \t\n\r".includes(text[i])) i++;
    if (i === start) fail(`expected a JSON value at ${i}`);
  };
  const out = new Map();
  ws();
  if (text[i] !== "{") fail("trial message is not a JSON object");
  i++;
  ws();
  if (text[i] === "}") return out;
  for (;;) {
    ws();
    const keyStart = i;
    skipString();
    const key = JSON.parse(text.slice(keyStart, i));
    ws();
    if (text[i] !== ":") fail(`expected ':' after key ${key}`);
    i++;
    ws();
    const valueStart = i;
    skipValue();
    if (out.has(key)) fail(`duplicate top-level key ${key}`);
    out.set(key, text.slice(valueStart, i));
    ws();
    if (text[i] === ",") {
      i++;
      continue;
    }
    if (text[i] === "}") return out;
    fail(`expected ',' or '}' at ${i}`);
  }
}

function seedOf(raw, parsedValue, name) {
  if (raw === undefined) fail(`trial message has no ${name}`);
  const form = raw.startsWith('"') ? "string" : "integer";
  const digits = form === "string" ? JSON.parse(raw) : raw;
  if (!/^-?(0|[1-9]\d*)$/.test(digits)) fail(`${name} is not a decimal integer: ${raw}`);
  // JSON.parse keeps a string exactly and rounds a number beyond 2^53 to the nearest double, as
  // Number(BigInt) does: the raw text must agree with it either way.
  const agrees = form === "string" ? parsedValue === digits : parsedValue === Number(BigInt(digits));
  if (!agrees) fail(`${name}: raw text ${raw} and JSON.parse value ${parsedValue} disagree`);
  return { value: BigInt(digits).toString(), form };
}

function decodeTrial(message) {
  const text = new TextDecoder("utf-8", { fatal: true }).decode(message.data);
  const data = JSON.parse(text);
  const raw = topLevelRawValues(text);
  const k = data.key;
  if (k === null || typeof k !== "object") fail(`trial message (sequence ${message.sequence}) has no key object`);
  for (const f of ["suite", "task"]) {
    if (typeof k[f] !== "string") fail(`trial key.${f} is not a string`);
  }
  for (const f of ["episode", "trial"]) {
    if (!Number.isSafeInteger(k[f]) || k[f] < 0) fail(`trial key.${f} is not a non-negative integer`);
  }
  const repeat = data.repeat ?? 0;
  if (!Number.isSafeInteger(repeat) || repeat < 0) fail(`trial repeat ${repeat} is not a non-negative integer`);
  let key = `${k.suite}/${k.task}/${k.episode}/${k.trial}`;
  if (repeat > 0) key += `#${repeat}`;
  const scene = seedOf(raw.get("scene_seed"), data.scene_seed, "scene_seed");
  const noise = seedOf(raw.get("noise_seed"), data.noise_seed, "noise_seed");
  if (scene.form !== noise.form) fail(`trial ${key}: scene_seed is a ${scene.form}, noise_seed a ${noise.form}`);
  return {
    trial: {
      key,
      scene_seed: scene.value,
      noise_seed: noise.value,
      sequence: message.sequence,
      log_time: message.logTime.toString(),
      status: data.status,
      success: data.success,
    },
    form: scene.form,
  };
}

// ---- McapStreamReader over the whole file, fed in pieces as it is read from disk.
async function streamRecords(path) {
  const reader = new McapStreamReader({ validateCrcs: true, includeChunks: true });
  const records = [];
  for await (const piece of createReadStream(path, { highWaterMark: 4096 })) {
    reader.append(new Uint8Array(piece.buffer, piece.byteOffset, piece.byteLength));
    for (let record; (record = reader.nextRecord()); ) {
      records.push(record);
    }
  }
  if (!reader.done()) {
    fail(`stream reader: file ended before the footer and closing magic (${reader.bytesRemaining()} bytes unparsed)`);
  }
  return records;
}

function sameList(a, b, what) {
  if (JSON.stringify(a) !== JSON.stringify(b)) {
    fail(`${what} differ: ${JSON.stringify(a)} vs ${JSON.stringify(b)}`);
  }
}

function messageFingerprint(m) {
  return `${m.channelId}:${m.sequence}:${m.logTime}:${m.publishTime}:${Buffer.from(m.data).toString("base64")}`;
}

async function readOne(path) {
  const bytes = new Uint8Array(await readFile(path));
  const warnings = [];

  // 1. The spec-level walk and the CRCs computed here.
  const walk = walkTopLevel(bytes);
  const { footer, dataEnd } = walk;
  const summaryCrcOk =
    footer.summaryCrc === 0
      ? null
      : crc32(bytes.subarray(Number(footer.summaryStart), footer.offset + 1 + 8 + 8 + 8)) === footer.summaryCrc;
  const dataSectionCrcOk = dataEnd.crc === 0 ? null : crc32(bytes.subarray(0, dataEnd.offset)) === dataEnd.crc;
  const chunksOk = walk.chunks.every((c) => c.ok !== false);
  const attachmentsOk = walk.attachments.every((a) => a.ok !== false);
  // A CRC mismatch found here is reported before anything the libraries would say about it.
  const problems = [];
  if (summaryCrcOk === false) problems.push(`summary CRC mismatch (footer says ${footer.summaryCrc})`);
  if (dataSectionCrcOk === false) problems.push(`data section CRC mismatch (DataEnd says ${dataEnd.crc})`);
  for (const c of walk.chunks.filter((c) => c.ok === false)) problems.push(`chunk CRC mismatch (chunk at ${c.offset})`);
  for (const a of walk.attachments.filter((a) => a.ok === false)) problems.push(`attachment CRC mismatch (${a.name})`);
  if (problems.length) fail(problems.join("; "));
  if (footer.summaryCrc === 0) warnings.push("footer summary_crc is 0 (no summary CRC)");
  if (dataEnd.crc === 0) warnings.push("DataEnd data_section_crc is 0 (no data section CRC)");
  if (footer.summaryStart === 0n) fail("the file has no summary section (summary_start is 0)");
  if (footer.summaryStart !== BigInt(dataEnd.offset + 1 + 8 + 4)) {
    fail(`summary_start ${footer.summaryStart} does not follow the DataEnd record at ${dataEnd.offset}`);
  }

  // 2. McapStreamReader, CRC validation on, every record in file order.
  const streamed = await streamRecords(path);
  const sHeader = streamed[0];
  if (sHeader?.type !== "Header") fail("stream reader: first record is not a Header");
  const sChunks = streamed.filter((r) => r.type === "Chunk");
  const sAttachments = streamed.filter((r) => r.type === "Attachment");
  const sMetadata = streamed.filter((r) => r.type === "Metadata");
  const sStatistics = streamed.filter((r) => r.type === "Statistics");
  const sDataEnd = streamed.filter((r) => r.type === "DataEnd");
  const sFooter = streamed.filter((r) => r.type === "Footer");
  const sUnknown = streamed.filter((r) => r.type === "Unknown");
  if (sUnknown.length) warnings.push(`${sUnknown.length} records of unknown opcode`);
  if (sDataEnd.length !== 1 || sDataEnd[0].dataSectionCrc !== dataEnd.crc) fail("stream reader: DataEnd disagrees");
  if (sFooter.length !== 1 || sFooter[0].summaryCrc !== footer.summaryCrc || sFooter[0].summaryStart !== footer.summaryStart) {
    fail("stream reader: Footer disagrees");
  }
  for (const chunk of sChunks) {
    // the stream reader checked it already (validateCrcs); check again here with our CRC-32
    if (chunk.uncompressedCrc !== 0 && crc32(chunk.records) !== chunk.uncompressedCrc) {
      fail("stream reader: a chunk CRC does not match");
    }
  }

  // 3. McapIndexedReader over a file handle: summary CRC (checked by the library when non-zero),
  // indexes, statistics, metadata, attachments (CRC-checked) and messages (CRC-checked chunks).
  const handle = await open(path, "r");
  let indexed;
  const iMetadata = [];
  const iAttachments = [];
  const iMessages = [];
  try {
    const readable = new FileHandleReadable(handle, bytes.length);
    indexed = await McapIndexedReader.Initialize({ readable });
    for await (const m of indexed.readMetadata()) iMetadata.push(m);
    for await (const a of indexed.readAttachments({ validateCrcs: true })) iAttachments.push(a);
    const trialChannelIds = [...indexed.channelsById.values()].filter((c) => c.topic === TRIAL_TOPIC);
    if (trialChannelIds.length) {
      for await (const m of indexed.readMessages({ topics: [TRIAL_TOPIC], validateCrcs: true })) iMessages.push(m);
    }
  } finally {
    await handle.close();
  }
  if (indexed.header.profile !== sHeader.profile || indexed.header.library !== sHeader.library) {
    fail("indexed and stream readers disagree on the Header");
  }
  if ((indexed.dataSectionCrc ?? 0) !== dataEnd.crc || indexed.dataEndOffset !== BigInt(dataEnd.offset)) {
    fail("indexed reader: DataEnd disagrees");
  }

  // Chunks: the walk, the stream reader, the chunk indexes and the statistics agree.
  const chunksWithoutCrc = walk.chunks.filter((c) => c.ok === null).length;
  if (chunksWithoutCrc) warnings.push(`${chunksWithoutCrc} chunks without a CRC`);
  if (sChunks.length !== walk.chunks.length || indexed.chunkIndexes.length !== walk.chunks.length) {
    fail(`chunk counts disagree: walk ${walk.chunks.length}, stream ${sChunks.length}, index ${indexed.chunkIndexes.length}`);
  }
  sameList(
    indexed.chunkIndexes.map((c) => Number(c.chunkStartOffset)).sort((a, b) => a - b),
    walk.chunks.map((c) => c.offset),
    "chunk offsets (chunk indexes vs file)",
  );

  // Attachments.
  const attachmentNames = walk.attachments.map((a) => a.name);
  const attachmentsWithoutCrc = walk.attachments.filter((a) => a.ok === null).length;
  if (attachmentsWithoutCrc) warnings.push(`${attachmentsWithoutCrc} attachments without a CRC`);
  sameList(sAttachments.map((a) => a.name), attachmentNames, "attachment names (stream vs file)");
  sameList(iAttachments.map((a) => a.name), attachmentNames, "attachment names (index vs file)");
  sameList(
    indexed.attachmentIndexes.map((a) => Number(a.offset)),
    walk.attachments.map((a) => a.offset),
    "attachment offsets (index vs file)",
  );
  for (let i = 0; i < sAttachments.length; i++) {
    if (Buffer.compare(Buffer.from(sAttachments[i].data), Buffer.from(iAttachments[i].data)) !== 0) {
      fail(`attachment ${attachmentNames[i]}: stream and indexed readers read different data`);
    }
  }

  // Metadata.
  const metadataNames = sMetadata.map((m) => m.name);
  sameList(iMetadata.map((m) => m.name), metadataNames, "metadata names (index vs stream)");
  const runMetadata = sMetadata.filter((m) => m.name === RUN_METADATA);
  if (runMetadata.length !== 1) fail(`${runMetadata.length} '${RUN_METADATA}' metadata records (expected 1)`);
  const runJson = runMetadata[0].metadata.get("json");
  if (runJson === undefined) fail(`'${RUN_METADATA}' metadata has no 'json' entry`);
  if (iMetadata.find((m) => m.name === RUN_METADATA).metadata.get("json") !== runJson) {
    fail(`'${RUN_METADATA}' metadata: stream and indexed readers disagree`);
  }
  const runInfo = JSON.parse(runJson);
  const schemaVersion = runInfo.schema_version;
  const nTrials = runInfo.suite?.n_trials;
  if (schemaVersion === undefined) fail("run info has no schema_version");

  // Trial channel(s) (the stream reader and the summary agree on them).
  const sChannels = streamed.filter((r) => r.type === "Channel" && r.topic === TRIAL_TOPIC);
  const channelIds = new Set(sChannels.map((c) => c.id));
  const sSchemas = new Map(streamed.filter((r) => r.type === "Schema").map((s) => [s.id, s]));
  for (const channel of sChannels) {
    if (channel.messageEncoding !== "json") fail(`trial channel ${channel.id}: message encoding ${channel.messageEncoding}`);
    const schema = sSchemas.get(channel.schemaId);
    if (schema?.encoding !== "jsonschema") fail(`trial channel ${channel.id}: schema encoding ${schema?.encoding}`);
    const summaryChannel = indexed.channelsById.get(channel.id);
    if (summaryChannel?.topic !== TRIAL_TOPIC || summaryChannel.schemaId !== channel.schemaId) {
      fail(`trial channel ${channel.id} missing or different in the summary`);
    }
  }
  sameList(
    [...indexed.channelsById.values()].filter((c) => c.topic === TRIAL_TOPIC).map((c) => c.id).sort(),
    [...channelIds].sort(),
    "trial channel ids (summary vs stream)",
  );

  // Trials, in file order, from the stream reader; the indexed reader must read the same messages.
  const sMessages = streamed.filter((r) => r.type === "Message" && channelIds.has(r.channelId));
  sameList(sMessages.map(messageFingerprint).sort(), iMessages.map(messageFingerprint).sort(), "trial messages (stream vs index)");
  const trials = [];
  const forms = new Set();
  for (const m of sMessages) {
    const { trial, form } = decodeTrial(m);
    trials.push(trial);
    forms.add(form);
  }
  const seedForm = forms.size === 0 ? null : forms.size === 1 ? [...forms][0] : "mixed";

  // Statistics.
  const stats = indexed.statistics;
  let statisticsMessageCount = null;
  if (stats === undefined) {
    warnings.push("no Statistics record");
  } else {
    if (sStatistics.length !== 1 || sStatistics[0].messageCount !== stats.messageCount) {
      fail("stream and indexed readers disagree on the Statistics record");
    }
    statisticsMessageCount = 0;
    for (const id of channelIds) statisticsMessageCount += Number(stats.channelMessageCounts.get(id) ?? 0n);
    const allMessages = streamed.filter((r) => r.type === "Message").length;
    const checks = [
      ["message_count", stats.messageCount, BigInt(allMessages)],
      ["chunk_count", stats.chunkCount, walk.chunks.length],
      ["attachment_count", stats.attachmentCount, walk.attachments.length],
      ["metadata_count", stats.metadataCount, sMetadata.length],
      ["channel_count", stats.channelCount, indexed.channelsById.size],
      ["schema_count", stats.schemaCount, indexed.schemasById.size],
    ];
    for (const [name, got, want] of checks) {
      if (got !== want) warnings.push(`Statistics ${name} is ${got}, the file has ${want}`);
    }
    if (allMessages) {
      const times = streamed.filter((r) => r.type === "Message").map((m) => m.logTime);
      const min = times.reduce((a, b) => (b < a ? b : a));
      const max = times.reduce((a, b) => (b > a ? b : a));
      if (stats.messageStartTime !== min || stats.messageEndTime !== max) {
        warnings.push(`Statistics message times ${stats.messageStartTime}..${stats.messageEndTime}, messages ${min}..${max}`);
      }
    }
  }
  if (indexed.summaryOffsetsByOpcode.size === 0) warnings.push("no SummaryOffset records");

  return {
    path,
    profile: sHeader.profile,
    library: sHeader.library,
    schema_version: schemaVersion,
    n_trials: nTrials ?? null,
    summary_crc: footer.summaryCrc,
    summary_crc_ok: summaryCrcOk,
    data_section_crc: dataEnd.crc,
    data_section_crc_ok: dataSectionCrcOk,
    chunks: walk.chunks.length,
    chunk_crcs_ok: chunksOk,
    attachments: attachmentNames,
    attachment_crcs_ok: attachmentsOk,
    metadata: metadataNames,
    statistics_message_count: statisticsMessageCount,
    trials,
    seed_form: seedForm,
    warnings,
  };
}

async function main(paths) {
  if (paths.length === 0 || paths.some((p) => p === "-h" || p === "--help")) {
    process.stderr.write("usage: node read_run.mjs FILE...\n");
    return 2;
  }
  let failed = 0;
  for (const path of paths) {
    let line;
    try {
      line = JSON.stringify(await readOne(path));
    } catch (error) {
      failed++;
      const message = error instanceof ReadError ? error.message : `${error?.name ?? "Error"}: ${error?.message ?? error}`;
      process.stderr.write(`read_run.mjs: ${path}: ${message}\n`);
      line = JSON.stringify({ path, error: message });
    }
    process.stdout.write(line + "\n");
  }
  return failed ? 1 : 0;
}

process.exitCode = await main(process.argv.slice(2));
