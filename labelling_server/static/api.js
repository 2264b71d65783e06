"use strict";
// The JSON API call both pages make: an error carries the server's message and HTTP status.
async function api(method, url, body) {
  const response = await fetch(url, {
    method, headers: { "Content-Type": "application/json" },
    body: body === undefined ? undefined : JSON.stringify(body),
  });
  const data = await response.json().catch(() => ({}));
  if (!response.ok) { const e = new Error(data.detail || response.statusText); e.status = response.status; throw e; }
  return data;
}
