// Live updates for the icgd job pages. No build step, no dependencies.
// The job page follows /ui/jobs/{id}/events (EventSource) and falls back to polling
// /ui/jobs/{id}/status; the job list polls the status of each unfinished job. These /ui
// routes take the browser's session cookie (the /v1 API takes bearer tokens only); when the
// session ends (signed out elsewhere, token revoked), the page goes to the sign-in form.
"use strict";

(function () {
  const TERMINAL = new Set(["succeeded", "failed", "cancelled"]);
  const EVENT_NAMES = ["message", "status", "progress", "update", "end", "done"];
  const PREVIEW_REFRESH_MS = 5000;

  // A stage's title comes with the job's progress record (written by the worker): the page
  // keeps no table of its own.
  function titleOf(stage) {
    const text = stage ? String(stage.title || stage.name || "") : "";
    return text ? text.charAt(0).toUpperCase() + text.slice(1) : "—";
  }

  function currentTitle(doc) {
    const stages = Array.isArray(doc.stages) ? doc.stages : [];
    const current = stages.find(function (s) {
      return s && s.name === doc.stage;
    });
    return doc.stage ? titleOf(current || { name: doc.stage }) : "—";
  }

  function fmt(value, digits) {
    const x = Number(value);
    return value === null || value === undefined || !Number.isFinite(x)
      ? "—"
      : x.toPrecision(digits);
  }

  function fraction(doc) {
    if (doc.status === "succeeded") return 1;
    const p = Number(doc.progress);
    return Number.isFinite(p) ? Math.min(1, Math.max(0, p)) : 0;
  }

  function field(root, name) {
    return root.querySelector('[data-field="' + name + '"]');
  }

  function setText(el, text) {
    if (el && el.textContent !== text) el.textContent = text;
  }

  function setStatusBadge(el, status) {
    if (!el) return;
    setText(el, status);
    el.className = "badge status-" + status;
  }

  function setProgress(root, doc) {
    const p = fraction(doc);
    const bar = field(root, "progress");
    if (bar) {
      bar.value = p;
      bar.textContent = Math.round(100 * p) + " %";
    }
    setText(field(root, "percent"), Math.round(100 * p) + " %");
  }

  function jobUrl(id, rest) {
    return "/ui/jobs/" + encodeURIComponent(id) + rest;
  }

  function signInAgain() {
    const here = window.location.pathname + window.location.search;
    window.location.assign("/ui/login?next=" + encodeURIComponent(here));
  }

  async function getStatus(id) {
    const response = await fetch(jobUrl(id, "/status"), {
      headers: { Accept: "application/json" },
      cache: "no-store",
      credentials: "same-origin",
    });
    if (response.status === 401) {
      signInAgain();
      throw new Error("signed out");
    }
    if (!response.ok) throw new Error("status " + response.status);
    return response.json();
  }

  // ---- job page --------------------------------------------------------------------
  function stageRow(stage) {
    const tr = document.createElement("tr");
    tr.dataset.stage = stage.name;
    const th = document.createElement("th");
    th.scope = "row";
    th.textContent = titleOf(stage);
    const tdStatus = document.createElement("td");
    const badge = document.createElement("span");
    badge.dataset.field = "stage-status";
    tdStatus.appendChild(badge);
    const tdIter = document.createElement("td");
    const bar = document.createElement("progress");
    bar.dataset.field = "stage-progress";
    bar.setAttribute("aria-label", titleOf(stage) + " iterations");
    const count = document.createElement("span");
    count.dataset.field = "stage-count";
    tdIter.append(bar, " ", count);
    const tdErr = document.createElement("td");
    tdErr.dataset.field = "stage-error";
    const tdRms = document.createElement("td");
    tdRms.dataset.field = "stage-rms";
    tr.append(th, tdStatus, tdIter, tdErr, tdRms);
    return tr;
  }

  function updateStages(root, stages) {
    const body = field(root, "stages");
    if (!body || !Array.isArray(stages) || stages.length === 0) return;
    const empty = body.querySelector("tr.empty");
    if (empty) empty.remove();
    for (const stage of stages) {
      if (!stage || !stage.name) continue;
      let tr = body.querySelector('tr[data-stage="' + CSS.escape(stage.name) + '"]');
      if (!tr) {
        tr = stageRow(stage);
        body.appendChild(tr);
      }
      const total = Math.max(1, Number(stage.iterations_total) || 0);
      const iteration = Math.min(total, Number(stage.iteration) || 0);
      const status = String(stage.status || "pending");
      const badge = field(tr, "stage-status");
      setText(badge, status);
      badge.className = "badge stage-" + status;
      const bar = field(tr, "stage-progress");
      bar.max = total;
      bar.value = iteration;
      bar.textContent = iteration + "/" + total;
      setText(field(tr, "stage-count"), iteration + " / " + total);
      const metrics = stage.metrics || {};
      setText(field(tr, "stage-error"), fmt(metrics.error, 4));
      setText(field(tr, "stage-rms"), fmt(metrics.position_update_rms_A, 3));
    }
  }

  function refreshPreviews(root, id) {
    const box = root.ownerDocument.querySelector('[data-field="previews"]');
    if (!box) return;
    const stamp = Date.now();
    for (const figure of box.querySelectorAll("figure[data-preview]")) {
      const img = figure.querySelector("img");
      const link = figure.querySelector("a");
      const src = jobUrl(id, "/previews/" + figure.dataset.preview + ".png");
      const probe = new Image();
      probe.onload = function () {
        img.src = probe.src;
        if (link) link.href = probe.src;
        figure.hidden = false;
      };
      probe.onerror = function () {
        if (!img.complete || img.naturalWidth === 0) figure.hidden = true;
      };
      probe.src = src + "?v=" + stamp;
    }
  }

  function updateJob(root, doc, state) {
    const status = String(doc.status || "");
    root.dataset.status = status;
    setStatusBadge(field(root, "status"), status);
    setProgress(root, doc);
    setText(field(root, "stage-title"), currentTitle(doc));
    setText(field(root, "message"), doc.message ? String(doc.message) : "");
    const eta = Number(doc.eta_s);
    setText(
      field(root, "eta"),
      status === "running" && Number.isFinite(eta) ? "about " + Math.round(eta) + " s left" : ""
    );
    const errorBox = field(root, "error");
    if (errorBox) {
      const error = doc.error && doc.error.detail ? doc.error.kind + ": " + doc.error.detail : "";
      setText(errorBox, error);
      errorBox.hidden = !error;
    }
    updateStages(root, doc.stages);
    if (doc.attempt !== undefined) {
      const attempt = field(root, "attempt");
      if (attempt && doc.max_attempts) setText(attempt, doc.attempt + " of " + doc.max_attempts);
    }
    const now = Date.now();
    const stageChanged = doc.stage !== state.stage;
    state.stage = doc.stage;
    if (TERMINAL.has(status)) {
      const cancel = root.querySelector('[data-action="cancel"]');
      if (cancel) cancel.remove();
      refreshPreviews(root, state.id);
    } else if (stageChanged || now - state.previewsAt > PREVIEW_REFRESH_MS) {
      state.previewsAt = now;
      refreshPreviews(root, state.id);
    }
  }

  function follow(root, id) {
    const state = { id: id, stage: undefined, previewsAt: 0, done: false };
    const onDoc = function (doc) {
      if (!doc || typeof doc !== "object") return;
      state.last = Object.assign(state.last || {}, doc);
      updateJob(root, state.last, state);
      if (TERMINAL.has(state.last.status)) state.done = true;
    };
    let pollDelay = 1000;
    const poll = async function () {
      if (state.done) return;
      try {
        onDoc(await getStatus(id));
        pollDelay = 1000;
      } catch (err) {
        pollDelay = Math.min(10000, pollDelay * 2);
      }
      if (!state.done) window.setTimeout(poll, pollDelay);
    };
    if (!("EventSource" in window)) {
      poll();
      return;
    }
    let failures = 0;
    const source = new EventSource(jobUrl(id, "/events"));
    const onEvent = function (event) {
      failures = 0;
      let doc;
      try {
        doc = JSON.parse(event.data);
      } catch (err) {
        return;
      }
      if (event.type === "end" || TERMINAL.has(doc.status)) {
        // the stream's last word: fetch the full final document once
        source.close();
        getStatus(id).then(onDoc, function () {
          onDoc(doc);
        });
        return;
      }
      onDoc(doc);
    };
    for (const name of EVENT_NAMES) source.addEventListener(name, onEvent);
    source.onerror = function () {
      failures += 1;
      if (state.done || failures >= 3 || source.readyState === EventSource.CLOSED) {
        source.close();
        poll();
      }
    };
  }

  // The cancel button is a plain form (POST with the session's CSRF token, answered by a
  // redirect back to this page); the script only asks for confirmation first.
  function setupCancel(root, id) {
    const form = root.querySelector('form[data-action="cancel"]');
    if (!form) return;
    form.addEventListener("submit", function (event) {
      if (!window.confirm("Cancel job " + id + "? Partial results are kept.")) {
        event.preventDefault();
        return;
      }
      setText(field(root, "message"), "Cancellation requested…");
      const button = form.querySelector("button");
      if (button) window.setTimeout(function () { button.disabled = true; }, 0);
    });
  }

  function setupJobPage() {
    const root = document.getElementById("job");
    if (!root) return;
    const id = root.dataset.jobId;
    setupCancel(root, id);
    for (const figure of document.querySelectorAll("figure[data-preview]")) {
      const img = figure.querySelector("img");
      img.addEventListener("error", function () {
        figure.hidden = true;
      });
    }
    if (TERMINAL.has(root.dataset.status)) {
      refreshPreviews(root, id);
      return;
    }
    follow(root, id);
  }

  // ---- job list --------------------------------------------------------------------
  function setupJobList() {
    const rows = Array.from(document.querySelectorAll("tr[data-job-id]")).filter(
      (tr) => !TERMINAL.has(tr.dataset.status)
    );
    if (rows.length === 0) return;
    const tick = async function () {
      const pending = rows.filter((tr) => !TERMINAL.has(tr.dataset.status));
      await Promise.all(
        pending.map(async function (tr) {
          try {
            const doc = await getStatus(tr.dataset.jobId);
            tr.dataset.status = doc.status;
            setStatusBadge(field(tr, "status"), String(doc.status));
            setProgress(tr, doc);
            setText(field(tr, "stage"), currentTitle(doc));
          } catch (err) {
            /* keep the last state; try again next tick */
          }
        })
      );
      if (pending.length) window.setTimeout(tick, 2000);
    };
    window.setTimeout(tick, 1000);
  }

  document.addEventListener("DOMContentLoaded", function () {
    const page = document.body.dataset.page;
    if (page === "job") setupJobPage();
    else if (page === "jobs") setupJobList();
  });
})();
