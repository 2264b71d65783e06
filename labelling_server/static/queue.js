"use strict";
// The queue page: log in (name and password, an invite link, or just a name, as the server says),
// then counts per type and the open tasks, refreshed every 2 s.

const LOGIN_HINTS = {
  labellers: "Log in with the name and password your study's organiser gave you, or open your invite link.",
  token: "Your name is recorded with every answer you give. The access token is the study's.",
  open: "Your name is recorded with every answer you give.",
};

function cell(row, text) { const td = document.createElement("td"); td.textContent = text; row.appendChild(td); }

async function showLogin() {
  const { mode } = await api("GET", "/api/access");
  document.getElementById("password").hidden = mode !== "labellers";
  document.getElementById("password").required = mode === "labellers";
  document.getElementById("token").hidden = mode !== "token";
  document.getElementById("token").required = mode === "token";
  document.getElementById("login-hint").textContent = LOGIN_HINTS[mode];
  document.getElementById("login").hidden = false;
  document.getElementById("queue").hidden = true;
  document.getElementById("logout").hidden = true;
  document.getElementById("who").textContent = "";
}

async function refresh() {
  let q;
  try { q = await api("GET", "/api/queue"); }
  catch (e) { if (e.status === 401) { await showLogin(); return; } throw e; }
  document.getElementById("login").hidden = true;
  document.getElementById("queue").hidden = false;
  document.getElementById("logout").hidden = false;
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
    const holder = t.held ? "answered (undo window)" : t.leased_by || "-";
    for (const v of [t.task_id, t.type, t.items, t.answered, t.waiting_s, holder]) cell(row, v);
    tasks.appendChild(row);
  }
}

async function logIn(body) {
  try {
    await api("POST", "/api/login", body);
    document.getElementById("login-error").textContent = "";
    await refresh();
  } catch (e) { document.getElementById("login-error").textContent = e.message; await showLogin(); }
}

document.getElementById("login-form").addEventListener("submit", (event) => {
  event.preventDefault();
  const value = (id) => document.getElementById(id).value || null;
  logIn({ name: value("name"), password: value("password"), token: value("token") });
});
document.getElementById("logout").addEventListener("click", async () => {
  await api("POST", "/api/logout").catch(() => {});
  await refresh();
});

// An invite link is /#invite=<token>: the token stays out of server logs and Referer headers, and
// leaves the address bar once used. One opened in a tab already on this page changes only the hash.
function useInvite() {
  const invite = new URLSearchParams(location.hash.slice(1)).get("invite");
  if (!invite) return false;
  history.replaceState(null, "", location.pathname);
  logIn({ invite });
  return true;
}
window.addEventListener("hashchange", useInvite);
if (!useInvite()) refresh();
setInterval(() => { if (!document.getElementById("queue").hidden) refresh(); }, 2000);
