// The participant's page: consent, then each trial in a first-person three.js view.
// The world is drawn from the trial message's `world`, the foxglove.SceneUpdate that a
// recording's /world topic holds (as JSON); players' poses arrive every control step.
import * as THREE from "/static/vendor/three.module.min.js";

const KEYS = {
  KeyW: "w", KeyS: "s", KeyA: "a", KeyD: "d",
  ArrowLeft: "left", ArrowRight: "right", ArrowUp: "up", ArrowDown: "down",
  Space: "space", KeyC: "c", ControlLeft: "left_control", ControlRight: "right_control",
};
const $ = (id) => document.getElementById(id);

// What the tests (and a curious experimenter) can read: window.study.
const study = window.study = {
  scene: null,
  info: null, participant: null, trial: null, state: null, states: 0, errors: [],
  phase: "loading", done: false, frames: 0,
};

// ---- three.js scene ------------------------------------------------------------------

THREE.Object3D.DEFAULT_UP.set(0, 0, 1);  // the world is z up
const canvas = $("canvas");
const renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(1);
renderer.setSize(640, 480, false);
const scene = new THREE.Scene();
study.scene = scene;
scene.background = new THREE.Color().setRGB(0.61, 0.76, 0.9, THREE.SRGBColorSpace);
scene.add(new THREE.HemisphereLight(0xffffff, 0x606060, 2.2));
const sun = new THREE.DirectionalLight(0xffffff, 1.6);
sun.position.set(0.3, 0.5, 1.0);
scene.add(sun);
const camera = new THREE.PerspectiveCamera(75, 640 / 480, 0.05, 200);
camera.up.set(0, 0, 1);
let world = new THREE.Group();
scene.add(world);
let avatars = [];

function srgb(c) {
  return new THREE.Color().setRGB(c.r || 0, c.g || 0, c.b || 0, THREE.SRGBColorSpace);
}

function material(color) {
  const a = color && color.a !== undefined ? color.a : 1;
  return new THREE.MeshLambertMaterial({
    color: srgb(color || {}), transparent: a < 1, opacity: a, depthWrite: a >= 1,
    side: a < 1 ? THREE.DoubleSide : THREE.FrontSide,
  });
}

function place(mesh, pose) {
  const p = (pose && pose.position) || {}, q = (pose && pose.orientation) || {};
  mesh.position.set(p.x || 0, p.y || 0, p.z || 0);
  mesh.quaternion.set(q.x || 0, q.y || 0, q.z || 0, q.w === undefined ? 1 : q.w);
  return mesh;
}

function triangles(t) {
  const n = t.points.length, positions = new Float32Array(3 * n);
  const colors = new Float32Array(3 * n), c = new THREE.Color();
  t.points.forEach((p, i) => {
    positions.set([p.x || 0, p.y || 0, p.z || 0], 3 * i);
    const k = t.colors && t.colors[i] ? t.colors[i] : t.color || {};
    c.setRGB(k.r || 0, k.g || 0, k.b || 0, THREE.SRGBColorSpace);
    colors.set([c.r, c.g, c.b], 3 * i);
  });
  const g = new THREE.BufferGeometry();
  g.setAttribute("position", new THREE.BufferAttribute(positions, 3));
  g.setAttribute("color", new THREE.BufferAttribute(colors, 3));
  if (t.indices && t.indices.length) g.setIndex(t.indices);
  g.computeVertexNormals();
  const m = new THREE.MeshLambertMaterial({ vertexColors: true, side: THREE.DoubleSide });
  return place(new THREE.Mesh(g, m), t.pose);
}

// One foxglove.SceneUpdate (JSON) -> a group of meshes. Texts are Foxglove's labels for
// the experimenter, not part of what a player sees, so they are not drawn.
function buildWorld(update) {
  const group = new THREE.Group();
  for (const entity of update.entities || []) {
    for (const c of entity.cubes || []) {
      const s = c.size || {};
      const mesh = place(new THREE.Mesh(new THREE.BoxGeometry(s.x || 0, s.y || 0, s.z || 0),
                                        material(c.color)), c.pose);
      group.add(mesh);
    }
    for (const c of entity.cylinders || []) {
      const s = c.size || {}, r = (s.x || 0) / 2;
      const top = c.topScale === undefined ? 1 : c.topScale;
      const bottom = c.bottomScale === undefined ? 1 : c.bottomScale;
      const g = new THREE.CylinderGeometry(r * top, r * bottom, s.z || 0, 24);
      g.rotateX(Math.PI / 2);  // three's cylinders stand along y, Foxglove's along z
      const mesh = place(new THREE.Mesh(g, material(c.color)), c.pose);
      mesh.scale.set(1, (s.y || s.x || 1) / (s.x || 1), 1);
      group.add(mesh);
    }
    for (const c of entity.spheres || []) {
      const s = c.size || {};
      const mesh = place(new THREE.Mesh(new THREE.SphereGeometry(0.5, 32, 16),
                                        material(c.color)), c.pose);
      mesh.scale.set(s.x || 0, s.y || 0, s.z || 0);
      if (c.color && c.color.a < 1) mesh.renderOrder = 1;
      mesh.name = entity.id;
      group.add(mesh);
    }
    for (const t of entity.triangles || []) group.add(triangles(t));
  }
  return group;
}

function scoreSprite() {
  const canvas2d = document.createElement("canvas");
  canvas2d.width = 256; canvas2d.height = 64;
  const texture = new THREE.CanvasTexture(canvas2d);
  texture.colorSpace = THREE.SRGBColorSpace;
  // A constant size on screen (sizeAttenuation off), so the score reads at any distance.
  const sprite = new THREE.Sprite(new THREE.SpriteMaterial(
    { map: texture, depthTest: false, sizeAttenuation: false }));
  sprite.scale.set(0.24, 0.06, 1);
  sprite.renderOrder = 2;
  sprite.userData = { canvas2d, texture, text: null };
  return sprite;
}

function setScoreText(sprite, text) {
  if (sprite.userData.text === text) return;
  const { canvas2d, texture } = sprite.userData, ctx = canvas2d.getContext("2d");
  ctx.clearRect(0, 0, 256, 64);
  ctx.fillStyle = "rgba(0, 0, 0, 0.6)";
  ctx.fillRect(0, 0, 256, 64);
  ctx.fillStyle = "white";
  ctx.font = "bold 34px system-ui, sans-serif";
  ctx.textAlign = "center"; ctx.textBaseline = "middle";
  ctx.fillText(text, 128, 33);
  texture.needsUpdate = true;
  sprite.userData.text = text;
}

function buildAvatars(message) {
  for (const a of avatars) scene.remove(a.group);
  avatars = [];
  for (let i = 0; i < message.num_players; i++) {
    const [r, g, b, a] = message.avatar.colors[i];
    const group = new THREE.Group();
    const body = new THREE.Mesh(new THREE.SphereGeometry(1, 24, 12),
                                material({ r, g, b, a }));
    const nose = new THREE.Mesh(new THREE.ConeGeometry(0.12, 0.35, 12),
                                material({ r: 1, g: 1, b: 1, a: 1 }));
    nose.rotateZ(-Math.PI / 2);
    nose.position.set(message.avatar.radius + 0.1, 0, 0);
    const score = scoreSprite();
    group.add(body, nose, score);
    group.visible = false;
    scene.add(group);
    avatars.push({ group, body, score });
  }
}

function showState(message, state) {
  const radius = message.avatar.radius, crouch = message.avatar.crouch_radius;
  state.players.forEach((p, i) => {
    const a = avatars[i];
    if (!a) return;
    // The focal player is the camera; a dropped-out co-player is not seen.
    a.group.visible = i > 0 && p.visible;
    if (!p.p) return;  // a dropped-out co-player's pose is not sent
    const r = p.crouched ? crouch : radius;
    a.group.position.set(p.p[0], p.p[1], p.p[2]);
    a.group.rotation.set(0, 0, p.yaw);
    a.body.scale.set(r, r, r);
    a.score.position.set(0, 0, r + 0.6);
    setScoreText(a.score, `${i === 0 ? "you" : "co-player"}: ${p.score}`);
  });
  const [x, y, z] = state.eye, cp = Math.cos(state.pitch);
  camera.position.set(x, y, z);
  camera.lookAt(x + cp * Math.cos(state.yaw), y + cp * Math.sin(state.yaw),
                z + Math.sin(state.pitch));
  $("hud-time").textContent = `${state.time_left.toFixed(1)} s left`;
  $("hud-scores").textContent = state.players.map((p, i) =>
    (i === 0 ? "you" : (state.players.length > 2 ? `co-player ${i}` : "co-player")) +
    `: ${p.score}` + (i > 0 && !p.visible ? " (gone)" : "")).join("   ");
}

function render() {
  renderer.render(scene, camera);
  study.frames += 1;
}
study.render = render;

function frame() {
  render();
  requestAnimationFrame(frame);
}

// ---- keys ----------------------------------------------------------------------------

const held = new Set();
let socket = null;

function sendKeys() {
  if (socket && socket.readyState === WebSocket.OPEN) {
    socket.send(JSON.stringify({ type: "keys", keys: [...held].sort() }));
  }
}

window.addEventListener("keydown", (event) => {
  if (event.code === "Enter" && study.phase === "ready") { event.preventDefault(); start(); return; }
  const key = KEYS[event.code];
  if (!key || study.phase !== "playing") return;
  event.preventDefault();
  if (!held.has(key)) { held.add(key); sendKeys(); }
});
window.addEventListener("keyup", (event) => {
  const key = KEYS[event.code];
  if (!key) return;
  event.preventDefault();
  if (held.delete(key)) sendKeys();
});
window.addEventListener("blur", () => { if (held.size) { held.clear(); sendKeys(); } });

// Every round starts from no key held, and the server is told so whenever the page lets
// go of its keys (the server also drops keys sent outside a round).
function releaseKeys() {
  held.clear();
  sendKeys();
}

// ---- the session ---------------------------------------------------------------------

function overlay(title, text, button) {
  $("overlay").hidden = false;
  $("overlay-title").textContent = title;
  $("overlay-text").textContent = text;
  $("start").hidden = !button;
}

function start() {
  if (study.phase !== "ready" || !socket) return;
  held.clear();
  study.phase = "playing";
  $("overlay").hidden = true;
  canvas.focus();
  socket.send(JSON.stringify({ type: "start" }));
}
$("start").addEventListener("click", start);

function connect() {
  const url = (location.protocol === "https:" ? "wss://" : "ws://") + location.host + "/ws";
  socket = new WebSocket(url);
  socket.onopen = () => {
    $("status").textContent = "";
    socket.send(JSON.stringify({ type: "hello", ...study.participant }));
  };
  socket.onmessage = (event) => onMessage(JSON.parse(event.data));
  socket.onclose = () => {
    held.clear();
    if (study.done || study.phase === "refused") return;
    study.phase = "reconnecting";
    $("status").textContent = "Connection lost: reconnecting...";
    setTimeout(connect, 1500);
  };
}

function onMessage(m) {
  switch (m.type) {
    case "welcome":
      study.count = m.count;
      break;
    case "waiting":
      study.phase = "waiting";
      study.waiting = m;
      overlay(`Round ${m.index + 1} of ${m.count}`,
              `Every place is taken just now (${m.capacity} people are playing). ` +
              (m.position > 1 ? `${m.position - 1} ${m.position === 2 ? "person is" : "people are"} ` +
               "ahead of you. " : "You are next. ") +
              "Please keep this page open: your round starts by itself when a place frees up.",
              false);
      break;
    case "loading":
      study.phase = "loading";
      overlay(`Round ${m.index + 1} of ${m.count}`, "Loading the world...", false);
      break;
    case "trial":
      study.trial = m;
      study.state = m.state;
      scene.remove(world);
      world = buildWorld(m.world);
      scene.add(world);
      buildAvatars(m);
      showState(m, m.state);
      study.phase = "ready";
      overlay(`Round ${m.index + 1} of ${m.count}`,
              (m.trial.instructions || study.info.instructions || "").trim() +
              `\n\nThe round lasts ${Math.round(m.length * m.control_timestep)} seconds.`, true);
      break;
    case "state":
      study.state = m;
      study.states += 1;
      if (study.trial) showState(study.trial, m);
      break;
    case "trial_end":
      study.phase = "between";
      releaseKeys();
      overlay(`Round ${m.index + 1} done`, `Your score: ${m.score}` +
              (m.next ? "\n\nThe next round is loading..." : ""), false);
      break;
    case "done":
      study.phase = "done";
      study.done = true;
      overlay("Thank you!", `Every round is played. Your participant number is ` +
              `${study.participant.participant}. You may close this page.`, false);
      break;
    case "error":
      study.errors.push(m);
      if (m.code === "unauthorized") {
        localStorage.removeItem(storageKey());
        study.phase = "refused";
        $("status").textContent = "This browser's participant record was not accepted: reload the page.";
      } else if (m.code === "replaced") {
        study.phase = "refused";
        $("status").textContent = "This study continues in another tab or window.";
      }
      break;
  }
}

function storageKey() { return `goalcycle_study:${study.info.name}`; }

// A participant record as the server gives it; anything else (an error's JSON, a
// record edited by hand) is never stored or used.
function validParticipant(record) {
  return record !== null && typeof record === "object" &&
    typeof record.participant === "string" && /^p[0-9]{4,8}$/.test(record.participant) &&
    typeof record.key === "string" && /^[A-Za-z0-9_-]{8,64}$/.test(record.key) &&
    Object.keys(record).length === 2;
}

function savedParticipant() {
  let record = null;
  try { record = JSON.parse(localStorage.getItem(storageKey())); } catch (e) { record = null; }
  if (validParticipant(record)) return record;
  localStorage.removeItem(storageKey());
  return null;
}

const sleep = (ms) => new Promise((resolve) => setTimeout(resolve, ms));

// Sign-up, retried by itself while the server is busy (HTTP 429, with Retry-After) or
// cannot be reached; the participant is told to wait.
async function signUp() {
  for (let attempt = 0; ; attempt++) {
    let wait = Math.min(2 ** attempt, 10);
    try {
      const r = await fetch("/api/participants", { method: "POST" });
      let body = null;
      try { body = await r.json(); } catch (e) { body = null; }
      if (r.ok && validParticipant(body)) return body;
      if (r.status === 429) {
        const after = Number(r.headers.get("Retry-After") || (body && body.retry_after));
        if (after > 0) wait = Math.min(Math.max(after, 1), 30);
        $("consent-status").textContent = "Many people are joining at once: please wait, " +
          `this page tries again by itself in ${wait} s...`;
      } else {
        $("consent-status").textContent = "The study server did not accept the sign-up (" +
          ((body && body.detail) || `HTTP ${r.status}`) + `): trying again in ${wait} s...`;
      }
    } catch (e) {
      $("consent-status").textContent = `The study server cannot be reached: trying again in ${wait} s...`;
    }
    study.signupRetries = attempt + 1;
    await sleep(wait * 1000 + Math.random() * 500);
  }
}

async function studyInfo() {
  for (let attempt = 0; ; attempt++) {
    try {
      const response = await fetch("/api/study");
      if (response.ok) return await response.json();
    } catch (e) { /* the server is starting or unreachable: try again */ }
    $("title").textContent = "Waiting for the study server...";
    await sleep(Math.min(1000 * 2 ** attempt, 10000));
  }
}

async function main() {
  study.info = await studyInfo();
  document.title = study.info.title;
  $("title").textContent = study.info.title;
  requestAnimationFrame(frame);
  const saved = savedParticipant();
  if (saved) {
    study.participant = saved;
    $("game").hidden = false;
    connect();
    return;
  }
  $("consent").hidden = false;
  $("consent-text").textContent = study.info.consent.trim();
  $("study-instructions").textContent = study.info.instructions.trim();
  study.phase = "consent";
  $("agree").addEventListener("click", async () => {
    $("agree").disabled = true;
    study.phase = "signing_up";
    $("consent-status").textContent = "Signing up...";
    study.participant = await signUp();
    localStorage.setItem(storageKey(), JSON.stringify(study.participant));
    $("consent-status").textContent = "";
    $("consent").hidden = true;
    $("game").hidden = false;
    connect();
  });
}

main();
