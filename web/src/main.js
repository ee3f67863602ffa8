// ChoreoGraph Live viewer: the pose stream on the generated VRM mannequin (or the joint figure, or a dropped
// .vrm) with an orbit camera and floor grid, a HUD with the room's style, beat flashes, the replayed song in
// sync, and .vrma animations (choreograph dance -o x.vrma) played on the current avatar.
import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";
import { PoseStream } from "./stream.js";
import { loadModel } from "./avatar.js";

// ?fps=20|30|60, ?room=NAME, and ?servers=ws://a:8766,ws://b:8766 (or ?server=...): a list of servers or relays
// to try in turn (each a base address, or a full .../poses[/ROOM]?fps=N URL); default: the page's own server.
const params = new URLSearchParams(location.search);
const fps = [20, 30, 60].includes(Number(params.get("fps"))) ? Number(params.get("fps")) : 60;
const asked = params.get("room");
const room = /^[A-Za-z0-9_-]{1,64}$/.test(asked || "") ? asked : "";
const badRoom = asked !== null && asked !== "" && !room;  // said, not shown: the default room is not that room
const here = `${location.protocol === "https:" ? "wss" : "ws"}://${location.host}`;
const servers = (params.get("servers") || params.get("server") || here).split(",").map((s) => s.trim())
  .filter(Boolean);
function poseUrlOf(base) {
  if (/\/poses/.test(base)) return /[?&]fps=/.test(base) ? base : `${base}${base.includes("?") ? "&" : "?"}fps=${fps}`;
  return `${base.replace(/\/$/, "")}/poses${room ? `/${room}` : ""}?fps=${fps}`;
}
const poseUrls = servers.map(poseUrlOf);
// ?avatar=figure (the joint figure), ?avatar=URL (a .vrm to drive instead of the mannequin); ?vrma=URL (an
// animation to play on the avatar once it is loaded).
const avatarParam = params.get("avatar") || "";
const vrmaParam = params.get("vrma") || "";
const MANNEQUIN_URL = "avatar/mannequin.vrm";  // served by the page's own server from stream/assets/avatar
const httpOf = (url) => url.replace(/^ws/, "http").replace(/\/poses.*$/, "").replace(/\/$/, "");
let httpBase = httpOf(poseUrls[0]);  // the server now connected (for /healthz and the audio)

// ---------------------------------------------------------------- state (also read by the browser tests)
const S = {
  hello: null, last: null, lastAt: 0, frames: 0, missed: 0, beats: 0, motionBeats: 0, errors: [],
  avatar: null, avatarBones: [], connection: "connecting", status: "", arrivals: [], latencyMs: null,
  url: "", connections: 0, mode: "figure", avatars: { mannequin: null, custom: null }, animation: null,
  style: null, refused: [], hearing: null, dancing: null, roomMode: null,
};
window.__choreo = {
  get frames() { return S.frames; },
  get missed() { return S.missed; },
  get beats() { return S.beats; },
  get hello() { return S.hello; },
  get last() { return S.last ? { t: S.last.t, seq: S.last.seq, rotations: Array.from(S.last.rotations) } : null; },
  get errors() { return S.errors.slice(); },
  get url() { return S.url; },
  get urls() { return poseUrls.slice(); },
  get connections() { return S.connections; },
  get vrm() { return S.avatar ? { bones: S.avatarBones.slice(), name: S.avatar.name, mode: S.mode } : null; },
  get mode() { return S.mode; },
  get mannequin() { return S.avatars.mannequin !== null; },
  get animation() {
    return S.animation && S.avatar && S.avatar.playing
      ? { name: S.animation.name, duration: S.animation.duration, time: S.avatar.animationTime } : null;
  },
  get style() { return S.style; },
  get listening() { return S.hearing === null ? null : { hearing: S.hearing, dancing: S.dancing, mode: S.roomMode }; },
  get refused() { return S.refused.slice(); },
  get message() { return $("msg").textContent; },
  boneQuaternion: (name) => (S.avatar ? S.avatar.quaternion(name) : null),
  hipsPosition: () => (S.avatar ? S.avatar.hipsPosition() : null),
  loadBytes: async (bytes, name) => useFile(bytes.buffer ? bytes.buffer : bytes, name || "file"),
  setMode: (mode) => setMode(mode),
  refreshStyle: () => refreshStyle(),
  applyLast: () => {
    if (S.avatar && !S.avatar.playing && S.last && S.hello) {
      S.avatar.apply(S.hello, S.last, S.hello.parents.indexOf(-1), 0);
    }
  },
};

// ---------------------------------------------------------------- scene
const canvas = document.getElementById("view");
const renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(Math.min(2, window.devicePixelRatio || 1));
const scene = new THREE.Scene();
scene.background = new THREE.Color(0x14161c);
const camera = new THREE.PerspectiveCamera(45, 1, 0.05, 100);
camera.position.set(2.6, 1.2, 3.4);
const controls = new OrbitControls(camera, canvas);
controls.target.set(0, 0.2, 0);
controls.enableDamping = true;
scene.add(new THREE.HemisphereLight(0xdde6ff, 0x30281e, 1.4));
const sun = new THREE.DirectionalLight(0xffffff, 1.6);
sun.position.set(3, 6, 4);
scene.add(sun);
const grid = new THREE.GridHelper(12, 24, 0x5a6275, 0x2c313d);
scene.add(grid);
const gridColor = grid.material.color ? grid.material : null;

const figure = new THREE.Group();
scene.add(figure);
const joints = [];
const bones = [];
const colors = { left: 0x4ea1ff, right: 0xff8a3d, centre: 0xe8e8ec };
const cylinder = new THREE.CylinderGeometry(0.022, 0.022, 1, 10);
cylinder.translate(0, 0.5, 0);
const sphere = new THREE.SphereGeometry(0.04, 16, 12);

function side(name) {
  return name.startsWith("left") ? "left" : name.startsWith("right") ? "right" : "centre";
}

function buildFigure(hello) {
  figure.clear();
  joints.length = 0;
  bones.length = 0;
  hello.jointNames.forEach((n) => {
    const m = new THREE.Mesh(sphere, new THREE.MeshStandardMaterial({ color: colors[side(n)], roughness: 0.5 }));
    figure.add(m);
    joints.push(m);
  });
  hello.parents.forEach((p, j) => {
    if (p < 0) return;
    const c = colors[side(hello.jointNames[j])];
    const m = new THREE.Mesh(cylinder, new THREE.MeshStandardMaterial({ color: c, roughness: 0.6 }));
    figure.add(m);
    bones.push({ mesh: m, p, j });
  });
  grid.position.y = hello.floorY;
}

const up = new THREE.Vector3(0, 1, 0);
const va = new THREE.Vector3();
const vb = new THREE.Vector3();
function poseFigure(pos) {
  joints.forEach((m, j) => m.position.set(pos[3 * j], pos[3 * j + 1], pos[3 * j + 2]));
  for (const { mesh, p, j } of bones) {
    va.set(pos[3 * p], pos[3 * p + 1], pos[3 * p + 2]);
    vb.set(pos[3 * j], pos[3 * j + 1], pos[3 * j + 2]).sub(va);
    const len = vb.length();
    mesh.position.copy(va);
    mesh.scale.set(1, Math.max(len, 1e-4), 1);
    if (len > 1e-6) mesh.quaternion.setFromUnitVectors(up, vb.divideScalar(len));
  }
}

// ---------------------------------------------------------------- HUD
const $ = (id) => document.getElementById(id);
const flash = $("flash");
const beatDot = $("beat");
let flashTimer = 0;
function beatFlash() {
  flash.classList.add("on");
  beatDot.classList.add("on");
  if (gridColor) gridColor.color.setHex(0xffcc33);
  clearTimeout(flashTimer);
  flashTimer = setTimeout(() => {
    flash.classList.remove("on");
    beatDot.classList.remove("on");
    if (gridColor) gridColor.color.setHex(0xffffff);
  }, 110);
}
function message(text) { $("msg").textContent = text; }
function updateHud() {
  const now = performance.now();
  while (S.arrivals.length && now - S.arrivals[0] > 1000) S.arrivals.shift();
  $("state").textContent = S.connection === "connected" ? (S.status || (S.hello ? S.hello.state : "")) : S.connection;
  $("time").textContent = S.last ? `${S.last.t.toFixed(2)} s` : "–";
  $("fps").textContent = S.last ? `${S.arrivals.length}` : "–";
  $("missed").textContent = `${S.missed}`;
  $("latency").textContent = S.latencyMs === null ? "–" : `${S.latencyMs.toFixed(0)} ms`;
  $("beats").textContent = `${S.beats}`;
  $("server").textContent = S.url ? new URL(S.url.replace(/^ws/, "http")).host : "–";
  $("hearing").textContent = listeningText();
}
// What the room hears and whether it dances ("music · dancing", "speech · idle"), and the operator's mode when
// it is not auto.
function listeningText() {
  if (S.hearing === null) return "–";
  const mode = S.roomMode && S.roomMode !== "auto" ? ` (${S.roomMode})` : "";
  return `${S.hearing} · ${S.dancing ? "dancing" : "idle"}${mode}`;
}

// ---------------------------------------------------------------- audio in sync
const audio = new Audio();
audio.preload = "auto";
const audioButton = $("audio");
let audioOn = false;
let audioInfo = { speed: 1, loop: false };
audioButton.onclick = async () => {
  if (audioOn) {
    audio.pause();
    audioOn = false;
    audioButton.textContent = "play audio";
    return;
  }
  try {
    const h = await (await fetch(`${httpBase}/healthz`)).json();
    const own = roomAudio(h);
    if (own) audioInfo = own;
  } catch (err) { /* keep the defaults */ }
  audio.src = `${httpBase}${S.hello.audio}`;
  audio.playbackRate = Math.min(4, Math.max(0.25, audioInfo.speed || 1));
  audioOn = true;
  audioButton.textContent = "stop audio";
  syncAudio(true);
  audio.play().catch((err) => message(`audio: ${err.message}`));
};
// The file this page's room replays (path, speed, looping) from a /healthz answer: its room's entry (null when
// that room replays none), else the top level (a server without rooms in its health).
function roomAudio(h) {
  const own = h.rooms && h.rooms[room || "default"];
  return (own ? own.audio : h.audio) || null;
}
function musicNow() {
  if (!S.last) return 0;
  return S.last.t + ((performance.now() - S.lastAt) / 1000) * (audioInfo.speed || 1);
}
function syncAudio(force) {
  if (!audioOn || !S.last) return;
  let target = musicNow();
  if (audioInfo.loop && audio.duration > 0) target %= audio.duration;
  if (force || Math.abs(audio.currentTime - target) > 0.25) audio.currentTime = Math.max(0, target);
}

// ---------------------------------------------------------------- avatars and .vrma animations
const modeSelect = $("avatar");
const animButton = $("animation");

// Shows what `mode` names: "mannequin", "custom" (a loaded .vrm) or "figure" (the joint figure).
function setMode(mode) {
  const av = mode === "figure" ? null : S.avatars[mode];
  if (mode !== "figure" && !av) return false;
  if (S.avatar && S.avatar !== av) {
    S.avatar.stop();
    scene.remove(S.avatar.vrm.scene);
  }
  S.animation = null;
  animButton.disabled = true;
  S.avatar = av;
  S.mode = mode;
  S.avatarBones = av && S.hello ? av.bones(S.hello.boneNames) : [];
  if (av) scene.add(av.vrm.scene);
  figure.visible = !av;
  modeSelect.value = mode;
  return true;
}

function refuse(name, err) {
  const why = err && err.message ? err.message : String(err);
  S.refused.push(`${name}: ${why}`);
  message(`cannot use ${name}: ${why}; keeping the ${S.mode === "figure" ? "stick figure" : S.avatar.name}`);
}

// A .vrm (becomes the avatar) or a .vrma (played on the current avatar); anything else is refused with
// a message and the current avatar stays.
async function useFile(buffer, name) {
  let model;
  try {
    model = await loadModel(buffer);
  } catch (err) {
    refuse(name, err);
    return null;
  }
  if (model.kind === "vrm") {
    const av = model.avatar;
    if (S.hello && S.hello.boneNames.length && !av.bones(S.hello.boneNames).length) {
      refuse(name, new Error("the VRM has none of the stream's humanoid bones"));
      return null;
    }
    if (S.avatars.custom) {
      if (S.avatar === S.avatars.custom) { S.avatar.stop(); scene.remove(S.avatar.vrm.scene); S.avatar = null; }
      S.avatars.custom.dispose();
    }
    S.avatars.custom = av;
    const opt = modeSelect.querySelector('option[value="custom"]');
    opt.disabled = false;
    opt.textContent = av.name === "avatar" ? name : av.name;
    setMode("custom");
    message(`avatar ${opt.textContent} loaded: ${S.avatarBones.length} bones driven`);
    return S.avatarBones.length;
  }
  return play(model.animation, name);
}

function play(animation, name) {
  if (!S.avatar) setMode(S.avatars.mannequin ? "mannequin" : S.avatars.custom ? "custom" : "figure");
  if (!S.avatar) {
    refuse(name, new Error("a .vrma needs an avatar to play on; load a .vrm first"));
    return null;
  }
  const duration = S.avatar.play(animation, S.hello ? S.hello.floorY : 0);
  S.animation = { name, duration };
  animButton.disabled = false;
  message(`playing ${name} (${duration.toFixed(1)} s, looped) on ${S.avatar.name}; "stop .vrma" follows the stream again`);
  return duration;
}

async function fetchFile(url) {
  const r = await fetch(url);
  if (!r.ok) throw new Error(`${url}: HTTP ${r.status}`);
  return r.arrayBuffer();
}

async function loadMannequin() {
  try {
    const model = await loadModel(await fetchFile(MANNEQUIN_URL));
    if (model.kind !== "vrm") throw new Error("not a VRM avatar");
    S.avatars.mannequin = model.avatar;
    model.avatar.name = "mannequin";
  } catch (err) {
    modeSelect.querySelector('option[value="mannequin"]').disabled = true;
    message(`no mannequin (${err.message}): showing the stick figure`);
  }
}

async function startAvatars() {
  if (avatarParam !== "figure") await loadMannequin();
  if (avatarParam && avatarParam !== "figure" && avatarParam !== "mannequin") {
    try {
      await useFile(await fetchFile(avatarParam), avatarParam.split("/").pop());
    } catch (err) { refuse(avatarParam, err); }
  }
  if (!S.avatars.custom || S.mode !== "custom") setMode(avatarParam === "figure" || !S.avatars.mannequin ? "figure" : "mannequin");
  if (vrmaParam) {
    try {
      await useFile(await fetchFile(vrmaParam), vrmaParam.split("/").pop());
    } catch (err) { refuse(vrmaParam, err); }
  }
  window.__choreo.ready = true;
}

modeSelect.onchange = () => { if (!setMode(modeSelect.value)) modeSelect.value = S.mode; };
animButton.onclick = () => {
  if (S.avatar) S.avatar.stop();
  S.animation = null;
  animButton.disabled = true;
  message("following the stream");
};
$("vrmfile").onchange = async (ev) => {
  const f = ev.target.files[0];
  if (f) await useFile(await f.arrayBuffer(), f.name);
  ev.target.value = "";
};
window.addEventListener("dragover", (ev) => { ev.preventDefault(); document.body.classList.add("dragging"); });
window.addEventListener("dragleave", () => document.body.classList.remove("dragging"));
window.addEventListener("drop", async (ev) => {
  ev.preventDefault();
  document.body.classList.remove("dragging");
  const f = ev.dataTransfer && ev.dataTransfer.files[0];
  if (f) await useFile(await f.arrayBuffer(), f.name);
});

// ---------------------------------------------------------------- the room's style (/healthz)
let styleTimer = 0;
async function refreshStyle() {
  clearTimeout(styleTimer);
  try {
    const h = await (await fetch(`${httpBase}/healthz`)).json();
    const info = (h.rooms && h.rooms[room || "default"]) || h;
    S.style = info.style ? { style: String(info.style), family: info.style_family || null } : null;
    $("style").textContent = styleText(S.style);
    if (info.mode) S.roomMode = String(info.mode);
  } catch (err) { /* the next try will tell */ }
  styleTimer = setTimeout(refreshStyle, 5000);
}
// The setting, and the family it dances now where that says more ("auto (street)").
function styleText(st) {
  if (!st) return "–";
  return st.family && st.family !== st.style ? `${st.style} (${st.family})` : st.style;
}

// ---------------------------------------------------------------- the stream
let lastSeq = null;
function onMessage(m) {
  if (m.type === "hello") {
    S.hello = m;
    S.status = "";  // a new connection (a reconnect, another server): its hello says the state until a status does
    lastSeq = null;
    S.hearing = null;  // until the first pose says what the room hears
    S.dancing = false;
    S.roomMode = m.roomMode;
    buildFigure(m);
    if (S.avatar) S.avatarBones = S.avatar.bones(m.boneNames);
    refreshStyle();
    audioButton.disabled = !m.audio;
    message(`${m.jointNames.length} joints, ${m.boneNames.length} bones, ${m.fps} fps, source ${m.source || "none"}`);
  } else if (m.type === "pose") {
    if (lastSeq !== null && m.seq > lastSeq + 1) S.missed += m.seq - lastSeq - 1;
    lastSeq = m.seq;
    S.last = m;
    S.lastAt = performance.now();
    S.frames += 1;
    S.arrivals.push(S.lastAt);
    const lat = Date.now() - m.sent * 1000;
    S.latencyMs = S.latencyMs === null ? lat : 0.9 * S.latencyMs + 0.1 * lat;
    if (m.musicBeat) { S.beats += 1; beatFlash(); }
    if (m.beat) S.motionBeats += 1;
    S.hearing = m.hearing;
    S.dancing = m.dancing;
  } else if (m.type === "status") {
    if (m.state === "started") refreshStyle();
    if (m.state === "started" && S.hello && !S.hello.audio) {  // a replay that began after we connected
      fetch(`${httpBase}/healthz`).then((r) => r.json()).then((h) => {
        const own = roomAudio(h);
        if (own && S.hello) { S.hello.audio = own.path; audioButton.disabled = false; }
      }).catch(() => {});
    }
    S.status = m.state === "ended" || m.state === "lost" ? `${m.state}` : m.state === "started" ? "streaming" : m.state;
  }
}
if (badRoom) {
  S.errors.push(`bad room name ${asked}`);
  S.connection = "not connected";
  message(`bad room name "${asked}": use 1-64 letters, digits, - or _ (?room=NAME)`);
} else {
  new PoseStream(poseUrls, {
    onMessage,
    onState: (s) => { S.connection = s; },
    onUrl: (url) => { S.url = url; S.connections += 1; httpBase = httpOf(url); },
    onError: (err) => { S.errors.push(String(err.message || err)); message(String(err.message || err)); },
  });
}

// ---------------------------------------------------------------- render loop
let lastTick = performance.now();
const follow = new THREE.Vector3();
function resize() {
  const w = window.innerWidth;
  const h = window.innerHeight;
  renderer.setSize(w, h, false);
  camera.aspect = w / Math.max(1, h);
  camera.updateProjectionMatrix();
}
window.addEventListener("resize", resize);
resize();
function followTo(x, y, z, dt) {
  follow.set(x, y, z);
  const shift = follow.clone().sub(controls.target).multiplyScalar(Math.min(1, dt * 2));
  controls.target.add(shift);
  camera.position.add(shift);
}
function frame() {
  const now = performance.now();
  const dt = Math.min(0.1, (now - lastTick) / 1000);
  lastTick = now;
  if (S.avatar && S.avatar.playing) {  // a .vrma: the animation, not the stream, moves the avatar
    S.avatar.tick(dt);
    const hips = S.avatar.hipsPosition();
    if (hips) followTo(hips[0], hips[1] - 0.2, hips[2], dt);
  } else if (S.last && S.hello) {
    const pos = S.last.positions;
    poseFigure(pos);
    const root = 3 * S.hello.parents.indexOf(-1);
    followTo(pos[root], pos[root + 1] - 0.2, pos[root + 2], dt);
    if (S.avatar) S.avatar.apply(S.hello, S.last, root / 3, dt);
  }
  if (S.last && S.hello) syncAudio(false);
  controls.update();
  renderer.render(scene, camera);
  updateHud();
  requestAnimationFrame(frame);
}
requestAnimationFrame(frame);
startAvatars();
