// The pose stream: a WebSocket to /poses, msgpack decoding (protocol version 2), reconnects with back-off.
import { decode } from "@msgpack/msgpack";

export const PROTOCOL_VERSION = 2;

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
      stream: m.stream,
    };
  }
  if (m.type === "pose") {
    return {
      type: "pose", seq: m.seq, t: m.t, frame: m.frame, stream: m.stream, sent: m.sent, beat: !!m.beat,
      musicBeat: !!m.music_beat, positions: unpackArray(m.positions).data,
      rotations: m.rotations ? unpackArray(m.rotations).data : new Float32Array(0),
    };
  }
  if (m.type === "status") return { type: "status", state: m.state, t: m.t, stream: m.stream, detail: m.detail };
  return { type: m.type };
}

// Connects to url and calls onMessage(msg) for each message; reconnects with exponential back-off.
export class PoseStream {
  constructor(url, { onMessage, onState, onError }) {
    this.url = url;
    this.onMessage = onMessage;
    this.onState = onState || (() => {});
    this.onError = onError || (() => {});
    this.delay = 250;
    this.connect();
  }

  connect() {
    this.onState("connecting");
    const ws = new WebSocket(this.url);
    ws.binaryType = "arraybuffer";
    ws.onopen = () => { this.delay = 250; this.onState("connected"); };
    ws.onmessage = (ev) => {
      try {
        this.onMessage(decodeMessage(ev.data));
      } catch (err) {
        this.onError(err);
      }
    };
    ws.onclose = () => {
      this.onState("reconnecting");
      setTimeout(() => this.connect(), this.delay);
      this.delay = Math.min(8000, this.delay * 2);
    };
    this.ws = ws;
  }
}
