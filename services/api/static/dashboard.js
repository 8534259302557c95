// Operator dashboard: confirmations, actions without reload, and live updates by polling the
// server's HTML fragments (the same templates as the first render). Polling stops as soon as
// nothing on the page is active, except on the first page of the jobs list, which also takes in
// new jobs and so keeps asking (slower while nothing on it is active).
const body = document.body;
const csrf = body.dataset.csrf || "";
const pollMs = Number(body.dataset.pollMs || 2000);

async function getJson(url) {
  const response = await fetch(url, { headers: { Accept: "application/json" }, credentials: "same-origin" });
  if (response.status === 401) {
    window.location.assign("/login?next=" + encodeURIComponent(location.pathname + location.search));
    throw new Error("signed out");
  }
  if (!response.ok) throw new Error(url + ": HTTP " + response.status);
  return response.json();
}

function setLive(on) {
  const indicator = document.getElementById("live-indicator");
  if (indicator) indicator.hidden = !on;
  body.dataset.polling = on ? "1" : "0";
}

// --- jobs list -----------------------------------------------------------------------------
const jobsTable = document.getElementById("jobs");
const NEW_ROW_MS = 5000; // how long a row taken in live stays highlighted

function activeRowIds() {
  return [...document.querySelectorAll("#jobs tr[data-job-id][data-active='1']")].map((tr) => tr.dataset.jobId);
}

// Only the first page (newest first, no cursor) carries data-since: the server sets it.
function takesNewJobs() {
  return Boolean(jobsTable && jobsTable.dataset.since);
}

function listQuery(ids) {
  const params = new URLSearchParams(ids.map((id) => ["id", id]));
  if (takesNewJobs()) {
    // The page's own filter: the server selects new jobs with the list's filter code.
    for (const [name, value] of new URLSearchParams(jobsTable.dataset.filter || "")) params.append(name, value);
    params.set("since", jobsTable.dataset.since);
    params.set("added", jobsTable.dataset.added || "0");
  }
  return params.toString();
}

function rowElement(html) {
  const template = document.createElement("template");
  template.innerHTML = html.trim();
  return template.content.firstElementChild;
}

function replaceRow(tr, html) {
  const fresh = rowElement(html);
  // A refresh keeps the highlight of a row taken in a moment ago.
  if (tr.classList.contains("new-row")) fresh.classList.add("new-row");
  tr.replaceWith(fresh);
}

function takeNewRows(news) {
  jobsTable.dataset.since = news.since;
  const notice = document.getElementById("new-jobs");
  if (notice && news.notice) { notice.textContent = news.notice; notice.hidden = false; }
  if (news.total_html) document.getElementById("total").innerHTML = news.total_html;
  if (!news.rows.length) return;
  const tbody = jobsTable.tBodies[0];
  tbody.querySelector("td.empty")?.parentElement.remove();
  const rows = news.rows.map((row) => rowElement(row.html)); // newest first, as the list
  for (const tr of rows) tr.classList.add("new-row");
  tbody.prepend(...rows);
  jobsTable.dataset.added = String(Number(jobsTable.dataset.added || 0) + rows.length);
  setTimeout(() => {
    for (const row of news.rows) document.getElementById("job-" + row.id)?.classList.remove("new-row");
  }, NEW_ROW_MS);
}

// Fast while a row is active, slower while only new jobs can change the first page, else none.
function nextPollMs() {
  if (activeRowIds().length) return pollMs;
  if (takesNewJobs()) return Number(jobsTable.dataset.idlePollMs || 5000);
  return null;
}

async function pollList() {
  if (nextPollMs() === null) { setLive(false); return; }
  setLive(true);
  try {
    const data = await getJson("/dashboard/jobs/live?" + listQuery(activeRowIds()));
    for (const [id, row] of Object.entries(data.rows)) {
      const tr = document.getElementById("job-" + id);
      if (tr) replaceRow(tr, row.html);
    }
    if (data.new) takeNewRows(data.new);
    const counters = document.getElementById("counters");
    if (counters && data.counters_html) counters.innerHTML = data.counters_html;
  } catch (err) {
    console.warn(err);
  }
  const delay = nextPollMs();
  if (delay === null) setLive(false); else setTimeout(pollList, delay);
}

// --- job detail ----------------------------------------------------------------------------
let jobTimer = null;

async function refreshJob() {
  const section = document.getElementById("job");
  if (!section) return null;
  const data = await getJson("/dashboard/jobs/" + encodeURIComponent(section.dataset.jobId) + "/live");
  document.getElementById("job-status").innerHTML = data.status_html;
  document.getElementById("job-events").innerHTML = data.events_html;
  document.getElementById("job-uploads").innerHTML = data.uploads_html;
  document.getElementById("job-actions").innerHTML = data.actions_html;
  section.dataset.active = data.active ? "1" : "0";
  section.dataset.state = data.state;
  return data;
}

function scheduleJobPoll() {
  const section = document.getElementById("job");
  if (!section || jobTimer !== null) return;
  if (section.dataset.active !== "1") { setLive(false); return; }
  setLive(true);
  jobTimer = setTimeout(async () => {
    jobTimer = null;
    try { await refreshJob(); } catch (err) { console.warn(err); }
    scheduleJobPoll();
  }, pollMs);
}

// --- confirmations and actions -------------------------------------------------------------
document.addEventListener("submit", async (event) => {
  const form = event.target;
  if (!(form instanceof HTMLFormElement)) return;
  const question = form.dataset.confirm;
  if (question && !window.confirm(question)) { event.preventDefault(); return; }
  if (!form.classList.contains("action")) return; // plain post (bulk retry, test, sign out)
  event.preventDefault();
  const button = form.querySelector("button");
  if (button) button.disabled = true;
  try {
    const response = await fetch(form.action, {
      method: "POST",
      body: new FormData(form),
      headers: { Accept: "application/json", "X-CSRF-Token": csrf },
      credentials: "same-origin",
    });
    const data = await response.json().catch(() => ({}));
    if (!response.ok) window.alert(data.error || data.detail || "HTTP " + response.status);
    await refreshJob();
    scheduleJobPoll();
  } catch (err) {
    window.alert(String(err));
  } finally {
    if (button) button.disabled = false;
  }
});

if (jobsTable) setTimeout(pollList, nextPollMs() ?? pollMs);
if (document.getElementById("job")) scheduleJobPoll();
