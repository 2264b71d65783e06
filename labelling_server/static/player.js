"use strict";
// Clips on the labelling page. A clip is a JPEG sprite sheet (every frame in one image) drawn on a
// canvas. Clips that belong together (a comparison's two, the behaviours to choose among) share one
// Timeline: one clock drives them, so they start together once all are loaded and show the same
// step at every moment; its controls play, pause and seek them all. Time runs at the environment's
// real time (a clip's `fps`: its steps per simulated second) times the page's speed, which the
// person sets once for the page (`setSpeed`). To scripts, a player looks like a media element:
// currentTime and duration (seconds of real time), playbackRate, paused, play(), pause(); the
// clip's box holds it as `box.player`, its canvas shows the frame drawn in `data-frame`.

const SPEEDS = [0.25, 0.5, 1, 2, 4, 8];
const DEFAULT_FPS = 20;  // clips of another front-end's server that say nothing of their real time
const playback = { speed: 1, timelines: new Set(), listeners: [] };

function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "onclick") node.addEventListener("click", v); else if (k === "text") node.textContent = v; else node.setAttribute(k, v);
  }
  for (const child of children) node.appendChild(typeof child === "string" ? document.createTextNode(child) : child);
  return node;
}

const sprites = {};
function loadSprite(key) {
  if (!sprites[key]) {
    sprites[key] = (async () => {
      const geometry = await api("GET", `/media/${key}.json`);
      const image = new Image();
      image.src = `/media/${key}.jpg`;
      await image.decode();
      return { geometry, image };
    })();
    sprites[key].catch(() => { delete sprites[key]; });  // a later page may try again
  }
  return sprites[key];
}

// One clock for several players: the time of the longest clip, looping.
class Timeline {
  constructor() {
    this.players = [];
    this.rate = playback.speed;
    this.origin = 0;         // seconds of clip time when the clock last started or was set
    this.startedAt = null;   // performance.now() when it started; null: paused
    this.wanted = true;      // play once every player is loaded
    this.controls = [];
    playback.timelines.add(this);
  }

  get duration() { return Math.max(0, ...this.players.map((p) => p.duration)); }
  get paused() { return this.startedAt === null; }
  get fps() { return this.players.length ? this.players[0].fps : DEFAULT_FPS; }

  get time() {
    const period = this.duration;
    if (!period) return 0;
    const t = this.paused ? this.origin : this.origin + (performance.now() - this.startedAt) / 1000 * this.rate;
    return ((t % period) + period) % period;
  }

  get loaded() { return this.players.length > 0 && this.players.every((p) => p.sprite); }

  add(player) { this.players.push(player); }

  play() {
    this.wanted = true;
    if (this.paused && this.loaded) { this.startedAt = performance.now(); }
    this.update();
  }

  pause() {
    this.wanted = false;
    if (!this.paused) { this.origin = this.time; this.startedAt = null; }
    this.update();
  }

  seek(seconds) {
    this.origin = Math.max(0, Math.min(seconds, this.duration));
    if (!this.paused) this.startedAt = performance.now();
    this.update();
  }

  setRate(rate) {
    this.origin = this.time;
    if (!this.paused) this.startedAt = performance.now();
    this.rate = rate;
    this.update();
  }

  // A player finished loading: start together once all have.
  ready() {
    if (!this.loaded) return;
    for (const c of this.controls) c.enable();
    if (this.wanted && this.paused) { this.origin = 0; this.startedAt = performance.now(); }
    this.update();
  }

  attached() { return this.players.some((p) => p.canvas.isConnected); }

  update() {
    const t = this.time;
    for (const p of this.players) p.show(t);
    for (const c of this.controls) c.show(t);
  }

  // Play/pause, a scrubber over the steps of the longest clip, and where it is.
  control() {
    const button = el("button", { class: "play", text: "❚❚", disabled: "", title: "play or pause (P)" });
    const slider = el("input", { type: "range", min: "0", value: "0", step: "1", disabled: "" });
    const where = el("span", { class: "where hint" });
    const bar = el("div", { class: "controls" }, button, slider, where);
    const steps = () => Math.max(0, ...this.players.map((p) => p.count - 1));
    button.addEventListener("click", () => (this.paused ? this.play() : this.pause()));
    slider.addEventListener("input", () => this.seek(Number(slider.value) / this.fps));
    this.controls.push({
      enable: () => { button.removeAttribute("disabled"); slider.removeAttribute("disabled"); slider.max = String(steps()); },
      show: (t) => {
        const step = Math.min(Math.floor(t * this.fps + 1e-6), steps());
        if (document.activeElement !== slider) slider.value = String(step);
        button.textContent = this.paused ? "▶" : "❚❚";
        where.textContent = `step ${step} of ${steps()}`;
      },
    });
    return bar;
  }
}

// A clip drawn on a canvas by its timeline. Options: `label` (above it), `scale`, `frames` (the
// frame indices to play, in order; default all), `mark` (a frame outlined: a cluster member's step).
class Player {
  constructor(clip, timeline, { label = "", scale = 1, frames = null, mark = null, source = null } = {}) {
    this.clip = clip;
    this.timeline = timeline;
    timeline.add(this);
    this.fps = clip.fps || DEFAULT_FPS;
    this.scale = scale;
    this.frames = frames;
    this.mark = mark;
    this.highlight = null;   // a Set of frames outlined (the cluster in focus, on a segment's clip)
    this.sprite = null;
    this.shown = -1;
    this.canvas = el("canvas", { "data-clip": clip.clip });
    this.box = el("div", { class: "clip panel" });
    if (label) this.box.appendChild(el("div", { class: "label", text: label }));
    if (source) this.box.appendChild(el("div", { class: "source", text: source }));
    this.box.appendChild(el("div", { class: "loading", text: "rendering…" }));
    this.box.appendChild(this.canvas);
    this.box.player = this;
    loadSprite(clip.clip).then((sprite) => {
      const g = sprite.geometry;
      this.sprite = sprite;
      this.canvas.width = Math.round(g.frame_width * scale); this.canvas.height = Math.round(g.frame_height * scale);
      this.box.querySelector(".loading").remove();
      this.box.dataset.loaded = "true";
      this.timeline.ready();
      this.show(this.timeline.time, true);
    }).catch((e) => { this.box.querySelector(".loading").textContent = "could not load: " + e.message; });
  }

  get count() {
    if (this.frames) return this.frames.length;
    return this.sprite ? this.sprite.geometry.frames : this.clip.steps + 1;
  }
  get duration() { return this.count / this.fps; }
  get currentTime() { return Math.min(this.timeline.time, this.duration); }
  set currentTime(seconds) { this.timeline.seek(seconds); }
  get playbackRate() { return this.timeline.rate; }
  set playbackRate(rate) { this.timeline.setRate(rate); }
  get paused() { return this.timeline.paused; }
  play() { this.timeline.play(); }
  pause() { this.timeline.pause(); }

  // The sprite frame shown at clip time `t` (the last one once the clip is over).
  frameAt(t) {
    const i = Math.min(Math.floor(t * this.fps + 1e-6), this.count - 1);
    return this.frames ? this.frames[i] : i;
  }

  show(t, force = false) {
    if (!this.sprite) return;
    const i = this.frameAt(t);
    if (i === this.shown && !force) return;
    this.shown = i;
    const g = this.sprite.geometry;
    const col = i % g.columns, row = Math.floor(i / g.columns);
    const ctx = this.canvas.getContext("2d");
    ctx.drawImage(this.sprite.image, col * g.frame_width, row * g.frame_height, g.frame_width, g.frame_height,
      0, 0, this.canvas.width, this.canvas.height);
    if (i === this.mark || (this.highlight && this.highlight.has(i))) {
      ctx.strokeStyle = "#ff9800"; ctx.lineWidth = 4;
      ctx.strokeRect(2, 2, this.canvas.width - 4, this.canvas.height - 4);
    }
    this.canvas.dataset.frame = String(i);
  }
}

// One clip on a timeline of its own, playing, paused by a click (cluster members, stills).
function loopingClip(clip, options = {}) {
  const timeline = new Timeline();
  const player = new Player(clip, timeline, options);
  player.canvas.addEventListener("click", () => (timeline.paused ? timeline.play() : timeline.pause()));
  player.canvas.title = "click: play or pause";
  return player.box;
}

// Clips on one clock with one set of controls below them: [boxes in a row, the controls].
function syncedClips(entries) {
  const timeline = new Timeline();
  const players = entries.map(([clip, options]) => new Player(clip, timeline, options));
  return { timeline, players, row: el("div", { class: "row" }, ...players.map((p) => p.box)), controls: timeline.control() };
}

function setSpeed(speed) {
  playback.speed = speed;
  for (const t of playback.timelines) t.setRate(speed);
  for (const listener of playback.listeners) listener(speed);
}

function changeSpeed(by) {
  const i = SPEEDS.indexOf(playback.speed);
  setSpeed(SPEEDS[Math.max(0, Math.min(SPEEDS.length - 1, (i < 0 ? SPEEDS.indexOf(1) : i) + by))]);
}

function togglePlayback() {
  const live = [...playback.timelines].filter((t) => t.attached());
  const anyPlaying = live.some((t) => !t.paused);
  for (const t of live) if (anyPlaying) t.pause(); else t.play();
}

// The page's speed control: a select of SPEEDS, 1x being the environment's real time.
function speedControl(fps) {
  const select = el("select", { id: "speed", title: "playback speed ([ slower, ] faster)" });
  for (const s of SPEEDS) {
    select.appendChild(el("option", { value: String(s), text: s === 1 ? "1× (real time)" : `${s}×` }));
  }
  select.value = String(playback.speed);
  select.addEventListener("change", () => { setSpeed(Number(select.value)); select.blur(); });
  playback.listeners = [(s) => { select.value = String(s); }];  // one speed control on the page
  const rate = fps >= 10 ? `${Math.round(fps)} steps/s` : `a step every ${(1 / fps).toFixed(1)} s`;
  return el("span", { class: "speed" }, "Speed ", select, el("span", { class: "hint", text: ` real time: ${rate}` }));
}

function tick() {
  for (const t of playback.timelines) {
    if (!t.attached()) { playback.timelines.delete(t); continue; }
    if (!t.paused) t.update();
  }
  requestAnimationFrame(tick);
}
requestAnimationFrame(tick);
