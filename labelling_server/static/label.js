"use strict";
// The labelling page: takes the next task from the queue and shows its items one by one, with a
// view per feedback type. Clips are JPEG sprite sheets played on canvases. While it holds a task it
// sends a heartbeat, and gives the task back when it closes; the last answer can be undone for a
// while (the server holds the query's reply until then).

const FPS = 20;
const UNDO_MARGIN_S = 1;  // the page's window ends a little before the server's: an undo it offers is not too late
const state = { task: null, index: null, shownAt: 0, keys: {}, goal: "", undo: null };
const params = new URLSearchParams(location.search);
const types = params.get("types") ? params.get("types").split(",") : null;

function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "onclick") node.addEventListener("click", v); else if (k === "text") node.textContent = v; else node.setAttribute(k, v);
  }
  for (const child of children) node.appendChild(typeof child === "string" ? document.createTextNode(child) : child);
  return node;
}

// --- clips ------------------------------------------------------------------------------------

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
  }
  return sprites[key];
}

function drawFrame(canvas, sprite, i) {
  const g = sprite.geometry;
  const col = i % g.columns, row = Math.floor(i / g.columns);
  canvas.getContext("2d").drawImage(sprite.image, col * g.frame_width, row * g.frame_height,
    g.frame_width, g.frame_height, 0, 0, canvas.width, canvas.height);
}

// A looping player with play/pause and a scrubber; `label` is shown above it.
function clipPlayer(clip, label, scale = 1) {
  const canvas = el("canvas", { "data-clip": clip.clip });
  const slider = el("input", { type: "range", min: "0", value: "0" });
  const play = el("button", { text: "❚❚" });
  const box = el("div", { class: "clip panel" }, el("div", { text: label }), el("div", { class: "loading", text: "rendering…" }), canvas,
    el("div", { class: "controls" }, play, slider));
  let frame = 0, playing = true;
  loadSprite(clip.clip).then((sprite) => {
    const g = sprite.geometry;
    canvas.width = g.frame_width * scale; canvas.height = g.frame_height * scale;
    slider.max = String(g.frames - 1);
    box.querySelector(".loading").remove();
    box.dataset.loaded = "true";
    drawFrame(canvas, sprite, 0);
    const timer = setInterval(() => {
      if (!document.body.contains(canvas)) { clearInterval(timer); return; }
      if (!playing) return;
      frame = (frame + 1) % g.frames; slider.value = String(frame); drawFrame(canvas, sprite, frame);
    }, 1000 / FPS);
    slider.addEventListener("input", () => { playing = false; play.textContent = "▶"; frame = Number(slider.value); drawFrame(canvas, sprite, frame); });
  }).catch((e) => { box.querySelector(".loading").textContent = "could not load: " + e.message; });
  play.addEventListener("click", () => { playing = !playing; play.textContent = playing ? "❚❚" : "▶"; });
  return box;
}

// Small still frames of a clip (cluster members).
function thumbnails(clipKey, steps, size = 64, most = 8) {
  const box = el("div", { class: "thumbs" });
  const pick = steps.length <= most ? steps : Array.from({ length: most }, (_, i) => steps[Math.floor(i * steps.length / most)]);
  loadSprite(clipKey).then((sprite) => {
    const g = sprite.geometry;
    for (const step of pick) {
      const c = el("canvas", { title: "step " + step });
      c.height = size; c.width = Math.round(size * g.frame_width / g.frame_height);
      drawFrame(c, sprite, Math.min(step, g.frames - 1)); box.appendChild(c);
    }
  });
  return box;
}

// --- answering --------------------------------------------------------------------------------

async function submit(answer) {
  const task = state.task, index = state.index;
  try {
    const result = await api("POST", `/api/tasks/${task.task_id}/items/${index}`,
      { answer, client_seconds: (performance.now() - state.shownAt) / 1000, undoable: true });
    setError("");
    offerUndo(task, index, result.undo_s, result.done);
    if (result.done) { await nextTask(); } else { task.answered[index] = true; showItem(result.next_item); }
  } catch (e) { setError(e.message); }
  refreshCounts();
}

// --- undo -------------------------------------------------------------------------------------

let undoTimer = null;
function offerUndo(task, index, seconds, done) {
  clearInterval(undoTimer);
  const left = seconds - UNDO_MARGIN_S;
  state.undo = left > 0 ? { taskId: task.task_id, index, until: performance.now() + left * 1000, done } : null;
  showUndo();
  if (state.undo) undoTimer = setInterval(showUndo, 1000);
}

function showUndo() {
  const box = document.getElementById("undo");
  const left = state.undo ? Math.ceil((state.undo.until - performance.now()) / 1000) : 0;
  if (left <= 0) { state.undo = null; box.hidden = true; clearInterval(undoTimer); return; }
  const what = `item ${state.undo.index + 1} of task ${state.undo.taskId}`;
  document.getElementById("undo-text").textContent = state.undo.done
    ? `Answered ${what}: it goes to the learner in ${left} s.` : `Answered ${what}: undo for ${left} s more.`;
  box.hidden = false;
}

async function undo() {
  const last = state.undo;
  if (!last) return;
  offerUndo(null, 0, 0, false);
  try {
    const task = await api("POST", `/api/tasks/${last.taskId}/items/${last.index}/undo`);
    clearTimeout(waiting);
    state.task = task;  // any task the page had taken since went back to the queue
    startHeartbeat();
    setError("");
    showItem(last.index);
  } catch (e) { setError(e.message); }
  refreshCounts();
}

// --- holding the task: heartbeats, and giving it back when the page closes ---------------------

let heartbeat = null;
function startHeartbeat() {
  clearInterval(heartbeat);
  if (state.task) heartbeat = setInterval(beat, state.task.heartbeat_s * 1000);
}

async function beat() {
  const task = state.task;
  if (!task) return;
  try { await api("POST", `/api/tasks/${task.task_id}/heartbeat`); }
  catch (e) {
    if (state.task !== task) return;
    if (e.status === 401) { location.href = "/"; return; }
    if (e.status === 403 || e.status === 404) {  // it lapsed and someone took it, or it is gone
      setError(`Task ${task.task_id} went back to the queue while this page was away: here is the next one.`);
      await nextTask();
    }
  }
}

function giveBack() {
  // A beacon still goes out while the page unloads; the answers given so far stay on the server.
  if (state.task) navigator.sendBeacon(`/api/tasks/${state.task.task_id}/release`);
}

function setError(text) { document.getElementById("error").textContent = text; }

function buttons(choices) {
  // choices: [label, key, answer]; keys go into the page's shortcut table.
  const row = el("div", { class: "answers" });
  for (const [label, key, answer] of choices) {
    const shortcut = key && keyName(key) !== label.trim() ? el("kbd", { text: keyName(key) }) : "";  // "7" needs no "7" key cap
    row.appendChild(el("button", { text: `${label}`, "data-answer": JSON.stringify(answer), onclick: () => submit(answer) }, shortcut));
    if (key) state.keys[key] = () => submit(answer);
  }
  return row;
}

function steps(n) { return n === 1 ? "1 step" : `${n} steps`; }

function keyName(key) {
  return { ArrowLeft: "←", ArrowRight: "→", ArrowUp: "↑", ArrowDown: "↓", " ": "space", Enter: "Enter" }[key] || key;
}

// --- views per type ---------------------------------------------------------------------------

const views = {
  rating(item) {
    const scores = Array.from({ length: 10 }, (_, i) => [String(i + 1), i === 9 ? "0" : String(i + 1), i + 1]);
    return [el("div", { class: "row" }, clipPlayer(item, "the behaviour")), buttons(scores)];
  },
  comparison(item) {
    return [el("div", { class: "row" }, clipPlayer(item.first, "first"), clipPlayer(item.second, "second")),
      buttons([["First is better ", "ArrowLeft", "first"], ["About equal ", "=", "equal"], ["Second is better ", "ArrowRight", "second"]])];
  },
  demonstration(item) {
    if (item.drive) return driveView(item, false);
    return candidateView(item, false);
  },
  correction(item) {
    if (item.drive) return driveView(item, true);
    return candidateView(item, true);
  },
  description(item) { return regionView(item, true); },
  descriptive_preference(item) {
    return [el("div", { class: "row" }, regionPanel(item.first, "first region"), regionPanel(item.second, "second region")),
      buttons([["First region is better ", "ArrowLeft", "first"], ["About equal ", "=", "equal"], ["Second region is better ", "ArrowRight", "second"]])];
  },
};

const hints = {
  rating: "How good is this behaviour? 1 = very bad, 10 = very good.",
  comparison: "Which of the two behaviours is better?",
  demonstration: "Show good behaviour from this state.",
  correction: "Show behaviour better than the original, from the same start.",
  description: "Score each region of states (each cluster, shown by its frames in this segment): 1 = very bad, 10 = very good.",
  descriptive_preference: "Which region of states (the clusters each segment passes through) is better?",
};

function candidateView(item, correcting) {
  const parts = [];
  if (correcting) parts.push(el("div", { class: "row" }, clipPlayer(item.original, "original")));
  else parts.push(el("div", { class: "row" }, clipPlayer(item.start, "start state", 0.5)));
  const grid = el("div", { class: "row" });
  item.candidates.forEach((c, i) => grid.appendChild(clipPlayer(c, `behaviour ${i + 1}`, 0.75)));
  parts.push(el("p", { class: "hint", text: correcting ? "Choose the behaviour that is better than the original, or say none is." : "Choose the best behaviour." }), grid);
  const choices = item.candidates.map((_, i) => [`Behaviour ${i + 1} `, String(i + 1), { choice: i }]);
  if (correcting) choices.push(["None is better ", "n", { none: true }]);
  parts.push(buttons(choices));
  return parts;
}

function driveView(item, correcting) {
  const image = el("img", { alt: "the environment" });
  const status = el("span", { class: "hint" });
  const submitButton = el("button", { class: "primary", text: "Submit drive ", disabled: "" }, el("kbd", { text: "Enter" }));
  const task = state.task, index = state.index;
  async function act(action) {
    try {
      const r = await api("POST", `/api/tasks/${task.task_id}/items/${index}/drive`, { action });
      image.src = r.image;
      status.textContent = `${r.steps} / ${r.horizon} steps` + (r.ended ? " (done: submit it)" : "");
      if (r.steps > 0) submitButton.removeAttribute("disabled"); else submitButton.setAttribute("disabled", "");
      image.dataset.steps = String(r.steps);
    } catch (e) { setError(e.message); }
  }
  const keys = el("div", { class: "answers" });
  for (const a of item.actions) {
    keys.appendChild(el("button", { text: a.name + " ", onclick: () => act(a.index) }, el("kbd", { text: keyName(a.key) })));
    state.keys[a.key] = () => act(a.index);
  }
  keys.appendChild(el("button", { text: "Restart ", onclick: () => act(null) }, el("kbd", { text: "R" })));
  state.keys.r = () => act(null);
  submitButton.addEventListener("click", () => submit({ drive: true }));
  state.keys.Enter = () => submit({ drive: true });
  const parts = [];
  const row = el("div", { class: "row" });
  if (correcting) row.appendChild(clipPlayer(item.original, "original"));
  row.appendChild(el("div", { class: "drive panel" }, el("div", { text: "your drive" }), image, status));
  parts.push(row, el("p", { class: "hint", text: `Drive with the keys, up to ${item.horizon} steps.` }), keys);
  const finish = el("div", { class: "answers" }, submitButton);
  if (correcting) {
    finish.appendChild(el("button", { text: "No better behaviour ", onclick: () => submit({ none: true }) }, el("kbd", { text: "N" })));
    state.keys.n = () => submit({ none: true });
  }
  parts.push(finish);
  act(null);
  return parts;
}

function regionPanel(region, label) {
  const panel = el("div", { class: "panel" }, clipPlayer(region, label));
  for (const c of region.clusters) {
    panel.appendChild(el("div", { class: "cluster" }, el("div", { text: `cluster ${c.cluster_id}: ${steps(c.steps.length)} here` }), thumbnails(region.clip, c.steps, 40, 6)));
  }
  return panel;
}

function regionView(item) {
  const scores = {};
  const rows = [];
  let focus = 0;
  const submitButton = el("button", { class: "primary", text: "Submit scores ", disabled: "" }, el("kbd", { text: "Enter" }));
  function setFocus(i) { focus = i; rows.forEach((r, j) => r.classList.toggle("focused", j === i)); }
  function score(i, s) {
    scores[item.clusters[i].cluster_id] = s;
    rows[i].querySelectorAll(".scores button").forEach((b) => b.classList.toggle("chosen", Number(b.dataset.score) === s));
    if (Object.keys(scores).length === item.clusters.length) submitButton.removeAttribute("disabled");
    setFocus(Math.min(i + 1, rows.length - 1));
  }
  item.clusters.forEach((c, i) => {
    const scoreButtons = el("div", { class: "scores" });
    for (let s = 1; s <= 10; s++) scoreButtons.appendChild(el("button", { text: String(s), "data-score": String(s), onclick: () => score(i, s) }));
    const row = el("div", { class: "cluster", "data-cluster": String(c.cluster_id) },
      el("div", { text: `cluster ${c.cluster_id}`, style: "width:90px" }, el("br"), el("span", { class: "hint", text: `${steps(c.steps.length)} here, ${c.size} in all` })),
      thumbnails(item.clip, c.steps), scoreButtons);
    row.addEventListener("click", () => setFocus(i));
    rows.push(row);
  });
  for (let s = 1; s <= 10; s++) state.keys[s === 10 ? "0" : String(s)] = () => score(focus, s);
  const send = () => { if (Object.keys(scores).length === item.clusters.length) submit({ scores }); };
  submitButton.addEventListener("click", send);
  state.keys.Enter = send;
  setFocus(0);
  return [el("div", { class: "row" }, clipPlayer(item, "the segment")), el("div", { class: "panel" }, ...rows), el("div", { class: "answers" }, submitButton)];
}

// --- flow -------------------------------------------------------------------------------------

function showItem(index) {
  const task = state.task;
  state.index = index; state.keys = {};
  state.keys.s = () => submit(null);
  const item = task.items[index];
  document.getElementById("title").textContent =
    `${task.type.replace("_", " ")}: item ${index + 1} of ${task.items.length} (query ${task.query_id})`;
  document.getElementById("hint").textContent = `Goal: ${state.goal} ${hints[task.type]}`;
  const box = document.getElementById("item");
  box.replaceChildren(...views[task.type](item));
  box.dataset.type = task.type; box.dataset.task = task.task_id; box.dataset.index = String(index);
  document.getElementById("common").hidden = false;
  state.shownAt = performance.now();
}

let waiting = null;
async function nextTask() {
  clearTimeout(waiting);
  try {
    const { task } = await api("POST", "/api/next", { types });
    state.task = task;
    startHeartbeat();
    if (!task) {
      document.getElementById("title").textContent = "No query is waiting. This page checks again every 2 s.";
      document.getElementById("hint").textContent = "";
      document.getElementById("item").replaceChildren();
      document.getElementById("item").dataset.type = "";
      document.getElementById("common").hidden = true;
      state.keys = {};
      waiting = setTimeout(nextTask, 2000);
      return;
    }
    showItem(task.next_item);
  } catch (e) {
    if (e.status === 401) { location.href = "/"; return; }
    setError(e.message); waiting = setTimeout(nextTask, 2000);
  }
}

async function refreshCounts() {
  try {
    const q = await api("GET", "/api/queue");
    state.goal = q.goal;
    document.getElementById("env").textContent = `${q.env_id}, ${q.me}`;
    document.getElementById("counts").replaceChildren(...q.types.map((t) =>
      el("span", { text: `${t.replace("_", " ")}: ${q.answered[t] || 0} answered, ${q.waiting[t] || 0} waiting` })));
  } catch (e) { /* the next call says what is wrong */ }
}

document.getElementById("skip").addEventListener("click", () => submit(null));
document.getElementById("release").addEventListener("click", async () => {
  if (state.task) await api("POST", `/api/tasks/${state.task.task_id}/release`).catch((e) => setError(e.message));
  state.task = null;
  location.href = "/";
});
document.getElementById("undo-button").addEventListener("click", undo);
document.addEventListener("keydown", (event) => {
  if (event.target.tagName === "INPUT" && event.target.type !== "range") return;
  if (event.key.toLowerCase() === "u" && state.undo) { event.preventDefault(); undo(); return; }
  const action = state.keys[event.key] || state.keys[event.key.toLowerCase()];
  if (action) { event.preventDefault(); action(); }
});
window.addEventListener("pagehide", giveBack);
window.addEventListener("pageshow", (event) => { if (event.persisted) nextTask(); });  // back from the cache: it was given back
// A tab in the background keeps its task (heartbeats go on, if slower); back in front, say so at once.
document.addEventListener("visibilitychange", () => { if (document.visibilityState === "visible") beat(); });

setInterval(refreshCounts, 5000);
refreshCounts().then(nextTask);  // the goal first: every item's hint shows it
