// The pose stream: a WebSocket to /poses, msgpack decoding (protocol version 3), reconnects across a list of
// servers with back-off.
import { decode } from "@msgpack/msgpack";

export const PROTOCOL_VERSION = 3;

// {shape, data} -> Float32Array (copied: the bytes inside a message need not be 4-byte aligned).
export function unpackArray(a) {
  const bytes = a.data.slice();
  return { shape: a.shape, data: new Float32Array(bytes.buffer, bytes.byteOffset, bytes.byteLength / 4) };
}

export function decodeMessage(buffer) {
  const m = decode(new Uint8Array(buffer));
  if (!m || typeof m !== "object" || typeof m.type !== "string") throw new Error("not a protocol message");
  if (m.v !== PROTOCOL_VERSION) throw new Error(`protocol version ${m.v}; this viewer speaks ${PROTOCOL_VERSION}`);
  if (m.type === "hello") {
    const bones = m.bones || { names: [], parents: [] };
    return {
      type: "hello", fps: m.fps, jointNames: m.skeleton.joint_names, parents: m.skeleton.parents,
      boneNames: bones.names || [], boneParents: bones.parents || [],
      boneRest: bones.rest_positions ? unpackArray(bones.rest_positions).data : new Float32Array(0),
      floorY: m.floor_y || 0, audio: m.audio || "", latency: m.latency_s, state: m.state, source: m.source,
      stream: m.stream, roomMode: m.mode || "auto",
    };
  }
  if (m.type === "pose") {
    return {
      type: "pose", seq: m.seq, t: m.t, frame: m.frame, stream: m.stream, sent: m.sent, beat: !!m.beat,
      musicBeat: !!m.music_beat, hearing: m.hearing || "music", dancing: m.dancing !== false,
      positions: unpackArray(m.positions).data,
      rotations: m.rotations ? unpackArray(m.rotations).data : new Float32Array(0),
    };
  }
  if (m.type === "status") return { type: "status", state: m.state, t: m.t, stream: m.stream, detail: m.detail };
  return { type: m.type };
}

// Connects to one of urls (a list: a server and its relays, or several relays) and calls onMessage(msg) for
// each message. When a connection drops or cannot be made it tries the next URL in the list, waiting
// 250 ms after a drop and backing off exponentially (to 8 s, with jitter) while every attempt fails, so the
// viewers of a dead relay spread over the others and go on at the current music time.
export class PoseStream {
  constructor(urls, { onMessage, onState, onError, onUrl }) {
    this.urls = (Array.isArray(urls) ? urls : [urls]).filter(Boolean);
    if (!this.urls.length) throw new Error("no server address");
    this.onMessage = onMessage;
    this.onState = onState || (() => {});
    this.onError = onError || (() => {});
    this.onUrl = onUrl || (() => {});
    this.index = 0;
    this.failures = 0;  // attempts in a row that never opened
    this.connections = 0;
    this.connect();
  }

  get url() { return this.urls[this.index % this.urls.length]; }

  delay() {
    const base = Math.min(8000, 250 * 2 ** Math.max(0, this.failures - 1));
    return base * (0.8 + 0.4 * Math.random());
  }

  connect() {
    const url = this.url;
    this.onState("connecting");
    let opened = false;
    let ws;
    try {
      ws = new WebSocket(url);
    } catch (err) {  // a malformed address in the list: skip it
      this.onError(err);
      this.failures += 1;
      this.index += 1;
      setTimeout(() => this.connect(), this.delay());
      return;
    }
    ws.binaryType = "arraybuffer";
    ws.onopen = () => {
      opened = true;
      this.failures = 0;
      this.connections += 1;
      this.onUrl(url);
      this.onState("connected");
    };
    ws.onmessage = (ev) => {
      try {
        this.onMessage(decodeMessage(ev.data));
      } catch (err) {
        this.onError(err);
      }
    };
    ws.onclose = () => {
      if (!opened) this.failures += 1;
      this.index += 1;  // the next server in the list first: the one that failed may be gone
      this.onState("reconnecting");
      setTimeout(() => this.connect(), this.delay());
    };
    this.ws = ws;
  }
}
