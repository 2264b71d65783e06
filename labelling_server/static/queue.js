"use strict";
// The queue page: log in, then counts per type and the open tasks, refreshed every 2 s.

function cell(row, text) { const td = document.createElement("td"); td.textContent = text; row.appendChild(td); }

async function refresh() {
  let q;
  try { q = await api("GET", "/api/queue"); }
  catch (e) { if (e.status === 401) { document.getElementById("login").hidden = false; return; } throw e; }
  document.getElementById("login").hidden = true;
  document.getElementById("queue").hidden = false;
  document.getElementById("env").textContent = q.env_id;
  document.getElementById("goal").textContent = "Goal: " + q.goal;
  document.getElementById("who").textContent = "logged in as " + q.me;
  const people = Object.entries(q.answered_by).map(([who, n]) => `${who} ${n}`).join(", ");
  document.getElementById("mine").textContent = `You answered ${q.mine} items.` + (people ? ` By person: ${people}.` : "");
  const links = document.getElementById("type-links");
  if (!links.childElementCount) {
    for (const t of q.types) {
      const a = document.createElement("a"); a.href = "/label?types=" + t;
      const b = document.createElement("button"); b.textContent = t.replace("_", " "); a.appendChild(b); links.appendChild(a);
    }
  }
  const counts = document.getElementById("counts");
  counts.querySelectorAll("tr.data").forEach((r) => r.remove());
  for (const t of q.types) {
    const row = document.createElement("tr"); row.className = "data";
    cell(row, t); cell(row, q.waiting[t] || 0); cell(row, q.answered[t] || 0); counts.appendChild(row);
  }
  const tasks = document.getElementById("tasks");
  tasks.querySelectorAll("tr.data").forEach((r) => r.remove());
  for (const t of q.tasks) {
    const row = document.createElement("tr"); row.className = "data";
    for (const v of [t.task_id, t.type, t.items, t.answered, t.waiting_s, t.leased_by || "-"]) cell(row, v);
    tasks.appendChild(row);
  }
}

document.getElementById("login-form").addEventListener("submit", async (event) => {
  event.preventDefault();
  try {
    await api("POST", "/api/login", { name: document.getElementById("name").value, token: document.getElementById("token").value || null });
    await refresh();
  } catch (e) { document.getElementById("login-error").textContent = e.message; }
});

refresh();
setInterval(() => { if (!document.getElementById("queue").hidden) refresh(); }, 2000);
