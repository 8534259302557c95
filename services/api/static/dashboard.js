// Operator dashboard: confirmations, actions without reload, and live updates by polling the
// server's HTML fragments (the same templates as the first render). Polling stops as soon as
// nothing on the page is active.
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
function activeRowIds() {
  return [...document.querySelectorAll("#jobs tr[data-job-id][data-active='1']")].map((tr) => tr.dataset.jobId);
}

async function pollList() {
  const ids = activeRowIds();
  if (!ids.length) { setLive(false); return; }
  setLive(true);
  try {
    const query = ids.map((id) => "id=" + encodeURIComponent(id)).join("&");
    const data = await getJson("/dashboard/jobs/live?" + query);
    for (const [id, row] of Object.entries(data.rows)) {
      const tr = document.getElementById("job-" + id);
      if (tr) tr.outerHTML = row.html;
    }
    const counters = document.getElementById("counters");
    if (counters && data.counters_html) counters.innerHTML = data.counters_html;
  } catch (err) {
    console.warn(err);
  }
  if (activeRowIds().length) setTimeout(pollList, pollMs); else setLive(false);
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

if (document.getElementById("jobs")) setTimeout(pollList, pollMs);
if (document.getElementById("job")) scheduleJobPoll();
