"use strict";
// The labelling page: takes the next task from the queue and shows its items one by one, with a
// view per feedback type. Clips are played by player.js, at the environment's real time unless the
// person chose another speed, and the clips of an item that are compared on one clock. While it
// holds a task it sends a heartbeat, and gives the task back when it closes; the last answer can be
// undone for a while (the server holds the query's reply until then).

const UNDO_MARGIN_S = 1;  // the page's window ends a little before the server's: an undo it offers is not too late
const state = { task: null, index: null, shownAt: 0, keys: {}, goal: "", undo: null };
const params = new URLSearchParams(location.search);
const types = params.get("types") ? params.get("types").split(",") : null;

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

// Each view returns the elements of one item. Clips compared with each other share a timeline.
const views = {
  rating(item) {
    const scores = Array.from({ length: 10 }, (_, i) => [String(i + 1), i === 9 ? "0" : String(i + 1), i + 1]);
    const clips = syncedClips([[item, { label: "the behaviour" }]]);
    return [clips.row, clips.controls, buttons(scores)];
  },
  comparison(item) {
    const clips = syncedClips([[item.first, { label: "first" }], [item.second, { label: "second" }]]);
    return [clips.row, clips.controls,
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
  description(item) { return regionView(item); },
  descriptive_preference(item) {
    const clips = syncedClips([[item.first, { label: "first segment" }], [item.second, { label: "second segment" }]]);
    return [clips.row, clips.controls,
      el("div", { class: "row" }, clusterPanel(item.first, "first region", clips.players[0]), clusterPanel(item.second, "second region", clips.players[1])),
      buttons([["First region is better ", "ArrowLeft", "first"], ["About equal ", "=", "equal"], ["Second region is better ", "ArrowRight", "second"]])];
  },
};

const hints = {
  rating: "How good is this behaviour? 1 = very bad, 10 = very good.",
  comparison: "Which of the two behaviours is better? Both play on one clock: the same step at the same time.",
  demonstration: "Show good behaviour from this state.",
  correction: "Show behaviour better than the original, from the same start.",
  description: "Score each region of states (each cluster: its steps in this segment, and its members nearest its centre elsewhere): 1 = very bad, 10 = very good.",
  descriptive_preference: "Which region of states (the clusters each segment passes through) is better?",
};

function candidateView(item, correcting) {
  const parts = [];
  const entries = item.candidates.map((c, i) => [c, { label: `behaviour ${i + 1}`, source: c.source, scale: 0.75 }]);
  if (correcting) entries.unshift([item.original, { label: "original", scale: 0.75 }]);
  else parts.push(el("div", { class: "row" }, loopingClip(item.start, { label: "start state", scale: 0.5 })));
  const clips = syncedClips(entries);
  parts.push(el("p", { class: "hint", text: (correcting ? "Choose the behaviour that is better than the original, or say none is." : "Choose the best behaviour.")
    + " All start from the same state and play on one clock." }), clips.row, clips.controls);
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
  if (correcting) {
    const original = syncedClips([[item.original, { label: "original" }]]);
    row.appendChild(el("div", {}, original.row, original.controls));
  }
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

function pairs(n) { return n === 1 ? "1 pair" : `${n.toLocaleString("en")} pairs`; }

// One cluster: its steps in this segment (played on their own) and its members nearest its centre
// elsewhere (each a short clip around the member's step, outlined), with its size.
function clusterRow(region, c, scale) {
  const here = loopingClip(region, { label: `here: ${steps(c.steps.length)}`, frames: c.steps, scale });
  const members = (c.members || []).map((m, i) => loopingClip(m, { label: i === 0 ? "nearest its centre" : "next nearest", mark: m.mark, scale }));
  const clips = el("div", { class: "members" }, here, ...members);
  if (!members.length) clips.appendChild(el("div", { class: "hint", text: "no other member to show yet" }));
  return el("div", { class: "cluster", "data-cluster": String(c.cluster_id) },
    el("div", { class: "about" }, el("strong", { text: `cluster ${c.cluster_id}` }), el("br"),
      el("span", { class: "hint", text: `${steps(c.steps.length)} here, ${pairs(c.size)} in all` })), clips);
}

function clusterPanel(region, label, segment) {
  const rows = region.clusters.map((c) => clusterRow(region, c, 0.4));
  rows.forEach((row, i) => row.addEventListener("click", () => {
    rows.forEach((r, j) => r.classList.toggle("focused", i === j));
    segment.highlight = new Set(region.clusters[i].steps); segment.show(segment.timeline.time, true);
  }));
  return el("div", { class: "panel region" }, el("div", { class: "label", text: `${label}: ${region.clusters.length} clusters` }), ...rows);
}

function regionView(item) {
  const scores = {};
  const rows = [];
  let focus = 0;
  const segment = syncedClips([[item, { label: "the segment (the steps of the cluster in focus are outlined)" }]]);
  const submitButton = el("button", { class: "primary", text: "Submit scores ", disabled: "" }, el("kbd", { text: "Enter" }));
  function setFocus(i) {
    focus = i; rows.forEach((r, j) => r.classList.toggle("focused", j === i));
    const player = segment.players[0];
    player.highlight = new Set(item.clusters[i].steps); player.show(player.timeline.time, true);
  }
  function score(i, s) {
    scores[item.clusters[i].cluster_id] = s;
    rows[i].querySelectorAll(".scores button").forEach((b) => b.classList.toggle("chosen", Number(b.dataset.score) === s));
    if (Object.keys(scores).length === item.clusters.length) submitButton.removeAttribute("disabled");
    setFocus(Math.min(i + 1, rows.length - 1));
  }
  item.clusters.forEach((c, i) => {
    const scoreButtons = el("div", { class: "scores" });
    for (let s = 1; s <= 10; s++) scoreButtons.appendChild(el("button", { text: String(s), "data-score": String(s), onclick: () => score(i, s) }));
    const row = clusterRow(item, c, 0.6);
    row.appendChild(scoreButtons);
    row.addEventListener("click", () => setFocus(i));
    rows.push(row);
  });
  for (let s = 1; s <= 10; s++) state.keys[s === 10 ? "0" : String(s)] = () => score(focus, s);
  const send = () => { if (Object.keys(scores).length === item.clusters.length) submit({ scores }); };
  submitButton.addEventListener("click", send);
  state.keys.Enter = send;
  setFocus(0);
  return [segment.row, segment.controls, el("div", { class: "panel" }, ...rows), el("div", { class: "answers" }, submitButton)];
}

// The real time of an item: the first clip's steps per second.
function itemFps(item) {
  for (const clip of [item, item.first, item.original, item.start, ...(item.candidates || [])]) {
    if (clip && clip.fps) return clip.fps;
  }
  return null;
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
  const fps = itemFps(item);
  const playing = fps && !(item.drive && !item.original);  // a drive's start is a still
  document.getElementById("playback").replaceChildren(...(playing ? [speedControl(fps)] : []));
  state.keys.p = togglePlayback;
  state.keys["["] = () => changeSpeed(-1);
  state.keys["]"] = () => changeSpeed(1);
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
