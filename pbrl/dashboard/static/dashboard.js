// pbrl dashboard: draws each page from its JSON (/api/...), polled again and again, so that it
// follows the database without a reload. Text goes in with textContent only (names are users'),
// charts are plotly.js, served by the dashboard from the installed plotly package.
"use strict";

const PAGE = document.body.dataset.page;
const ITEM = document.body.dataset.item;
const API = {jobs: "/api/jobs", job: `/api/jobs/${ITEM}`, experiment: `/api/experiments/${ITEM}`,
             workers: "/api/workers"}[PAGE];
// An experiment page recomputes the report's statistics: it is asked for less often.
const POLL_MS = PAGE === "experiment" ? 5000 : 2000;
const main = document.getElementById("main");
// Zoom by dragging, reset by a double click, values on hover; no toolbar over the titles.
const PLOT_CONFIG = {displayModeBar: false, responsive: true};

// --- building blocks -----------------------------------------------------------------------

function el(tag, attrs, ...children) {
  const node = document.createElement(tag);
  for (const [key, value] of Object.entries(attrs || {})) {
    if (value === null || value === undefined || value === false) continue;
    if (key === "class") node.className = value;
    else if (key === "style") node.style.cssText = value;
    else node.setAttribute(key, value);
  }
  for (const child of children.flat(Infinity)) {
    if (child !== null && child !== undefined) node.append(child instanceof Node ? child : String(child));
  }
  return node;
}

// A page is a fixed sequence of slots (by id), filled anew at every poll.
function slot(id, cls) {
  let node = document.getElementById(id);
  if (!node) {
    node = el("div", {id, class: cls});
    main.append(node);
  }
  return node;
}

function fill(id, ...children) {
  const node = slot(id);
  node.replaceChildren(...children.flat(Infinity).filter((c) => c !== null && c !== undefined));
  return node;
}

function plot(node, traces, layout) {
  Plotly.react(node, traces, {margin: {t: 36, r: 12, b: 44, l: 60}, hovermode: "closest", ...layout}, PLOT_CONFIG);
}

function table(header, rows, empty) {
  if (!rows.length) return el("p", {class: "muted"}, empty || "none");
  return el("table", {}, el("thead", {}, el("tr", {}, header.map((h) => el("th", {}, h)))),
            el("tbody", {}, rows));
}

const cell = (value, cls) => el("td", {class: cls}, value);
const num = (value) => cell(value, "num");
const count = (n) => (n === null || n === undefined ? "-" : Number(n).toLocaleString("en-US", {maximumFractionDigits: 0}));
const fixed = (n, digits = 3) => (n === null || n === undefined ? "-" : Number(n).toFixed(digits));
const state = (s) => el("span", {class: `state ${s}`}, s);
const link = (href, text) => el("a", {href}, text);
const jobLink = (id) => link(`/jobs/${id}`, String(id));
const when = (t) => (t ? new Date(t * 1000).toISOString().replace("T", " ").slice(0, 19) + " UTC" : "-");

function duration(seconds) {
  if (seconds === null || seconds === undefined) return "-";
  const s = Math.floor(seconds);
  const pad = (n) => String(n).padStart(2, "0");
  return s >= 3600 ? `${Math.floor(s / 3600)}h${pad(Math.floor(s / 60) % 60)}m` : `${Math.floor(s / 60)}m${pad(s % 60)}s`;
}

function interval([mean, low, high], format = count) {
  if (mean === null) return "-";
  return low === null ? format(mean) : `${format(mean)} [${format(low)}, ${format(high)}]`;
}

// Timesteps, or for a crossplay job its pairs played (as `pbrl jobs --watch` draws them).
function progress(job) {
  const pairs = !job.timesteps_total && job.pairs_total;
  const total = pairs ? job.pairs_total : job.timesteps_total;
  if (!total) return el("span", {class: "muted"}, "-");
  const done = Math.min((pairs ? job.pairs_done : job.timesteps_done) || 0, total);
  const percent = (100 * done) / total;
  return el("span", {class: "progress", "data-done": done, "data-total": total},
            el("span", {class: "bar"}, el("div", {style: `width: ${percent.toFixed(1)}%`})),
            `${count(done)} / ${count(total)}${pairs ? " pairs" : ""} (${Math.round(percent)}%)`);
}

const plural = (n, word) => `${n} ${word}${n === 1 ? "" : "s"}`;

function stateCounts(jobs) {
  const counts = {};
  for (const job of jobs) counts[job.state] = (counts[job.state] || 0) + 1;
  return Object.entries(counts).map(([s, n]) => `${n} ${s}`).join(", ");
}

// --- Jobs ----------------------------------------------------------------------------------

function jobRow(job, depth) {
  const name = [job.kind, job.name ? ` ${job.name}` : ""];
  return el("tr", {"data-job": job.job_id},
    cell(jobLink(job.job_id)),
    cell(job.kind === "experiment" ? link(`/experiments/${job.job_id}`, name) : name, depth ? `tree${depth}` : null),
    cell(state(job.state)),
    cell(progress(job)),
    num(job.steps_per_s ? count(job.steps_per_s) : "-"),
    num(duration(job.eta_s)),
    cell(job.error, "error"));
}

function renderJobs(data) {
  const known = new Set(data.jobs.map((job) => job.job_id));
  const children = new Map();
  for (const job of data.jobs) {
    if (job.parent_id === null || !known.has(job.parent_id)) continue;
    if (!children.has(job.parent_id)) children.set(job.parent_id, []);
    children.get(job.parent_id).push(job);
  }
  // An experiment's tree: its victims (children that wait for nothing), each with its attacks
  // (the children that wait for it), then whatever else it holds.
  const rows = [];
  for (const job of data.jobs) {
    if (job.parent_id !== null && known.has(job.parent_id)) continue;
    rows.push(jobRow(job, 0));
    const kids = children.get(job.job_id) || [];
    const placed = new Set();
    for (const victim of kids.filter((kid) => kid.depends_on.length === 0)) {
      rows.push(jobRow(victim, 1));
      placed.add(victim.job_id);
      for (const attack of kids.filter((kid) => kid.depends_on.includes(victim.job_id) && !placed.has(kid.job_id))) {
        rows.push(jobRow(attack, 2));
        placed.add(attack.job_id);
      }
    }
    for (const kid of kids) if (!placed.has(kid.job_id)) rows.push(jobRow(kid, 1));
  }
  fill("heading", el("h1", {}, "Jobs"),
       el("p", {class: "muted"}, data.jobs.length ? `${plural(data.jobs.length, "job")}: ${stateCounts(data.jobs)}` : "no jobs yet"),
       data.truncated ? el("p", {class: "error"}, "only the first jobs are listed (the read is bounded)") : null);
  fill("jobs", table(["ID", "job", "state", "timesteps", "steps/s", "ETA", "error"], rows, "no jobs"));
}

// --- a job ---------------------------------------------------------------------------------

function renderJob(data) {
  const job = data.job, row = data.progress;
  const facts = [
    ["state", state(job.state)],
    ["timesteps", progress(row)],
    ["steps/s", row.steps_per_s ? count(row.steps_per_s) : "-"],
    ["ETA", duration(row.eta_s)],
    ["submitted", when(job.created_at)],
    ["started", when(job.started_at)],
    ["finished", when(job.finished_at)],
    ["experiment", job.parent_id !== null ? link(`/experiments/${job.parent_id}`, `experiment ${job.parent_id}`) : null],
    ["waits for", data.depends_on.length ? data.depends_on.map((id) => [jobLink(id), " "]) : null],
    ["children", data.children.length ? [link(`/experiments/${job.id}`, `${data.children.length} jobs: the experiment's page`)] : null],
    ["error", job.error ? el("span", {class: "error"}, job.error) : null],
  ].filter(([, value]) => value !== null);
  fill("heading", el("h1", {}, `job ${job.id}: ${job.kind}${job.name ? " " + job.name : ""}`),
       el("table", {id: "facts"}, facts.map(([key, value]) => el("tr", {}, el("th", {}, key), cell(value)))));

  const curves = slot("curves", "chart");
  plot(curves, data.curves.map((curve) => ({
    type: "scatter", mode: curve.timesteps.length > 1 ? "lines" : "markers", name: curve.slot, meta: curve.policy_id,
    x: curve.timesteps, y: curve.returns,
  })), {
    title: {text: "learning curves: mean episode return per iteration"},
    xaxis: {title: {text: "timesteps"}}, yaxis: {title: {text: "mean episode return"}},
    annotations: data.curves.length ? [] : [{text: "no metrics yet", showarrow: false, xref: "paper", yref: "paper", x: 0.5, y: 0.5}],
    // an attack's threshold, dashed, as on the experiment page
    shapes: data.exploitability.map((r) => hline(r.threshold, "#d62728", "dash")),
  });
  fill("curves-note", data.curves_truncated
    ? el("p", {class: "error"}, "the curves are cut at the dashboard's bound of points; pbrl query reads them all") : null);

  fill("policies", el("h2", {}, "Policies"), table(["policy", "side", "seed", "timesteps", "latest checkpoint"],
    data.policies.map((p) => el("tr", {}, cell(p.id), cell(p.side), num(p.seed), num(count(p.timesteps)),
                                 cell(p.latest_checkpoint ? p.latest_checkpoint.slice(0, 12) : "-")))));
  fill("leases", el("h2", {}, "Leases"),
    el("p", {class: "muted"}, "every lease granted: the worker that held it, when it was claimed, and what it recorded"),
    table(["task", "epoch", "worker", "claimed", "iterations", "to timesteps", "checkpoints", "resumed", "recorded from", "to"],
      data.leases.map((l) => el("tr", {}, num(l.task_id), num(l.lease_epoch), cell(l.worker || "-"), cell(when(l.claimed_at)),
        cell(l.first_iteration ? `${l.first_iteration}–${l.last_iteration}` : "-"), num(count(l.timesteps)),
        num(l.checkpoints), cell(l.resumed ? `yes, after iteration ${l.first_iteration - 1}` : "no"),
        cell(when(l.first_recorded_at)), cell(when(l.last_recorded_at)))), "no lease granted yet"));
  fill("tasks", el("h2", {}, "Tasks"), table(["task", "kind", "state", "attempt", "worker", "epoch", "last error"],
    data.tasks.map((t) => el("tr", {}, num(t.id), cell(t.kind), cell(state(t.state)),
      num(`${t.attempts}/${t.max_attempts}`), cell(t.lease_owner || "-"), num(t.lease_epoch), cell(t.last_error, "error")))));
  fill("checkpoints", el("h2", {}, "Checkpoints"), table(["policy", "timesteps", "iteration", "bytes", "sha256", "task", "epoch", "recorded"],
    data.checkpoints.map((c) => el("tr", {}, cell(c.policy_id), num(count(c.timesteps)), num(c.iteration),
      num(count(c.size_bytes)), cell(c.sha256.slice(0, 12)), num(c.task_id), num(c.lease_epoch), cell(when(c.created_at)))),
    "no checkpoint yet"));
  fill("results", data.exploitability.length ? [el("h2", {}, "Exploitability"), table(
    ["victim", "threshold", "timesteps to exploit (first)", "(held)", "adversary timesteps"],
    data.exploitability.map((r) => el("tr", {}, cell(r.victim_policy_id), num(fixed(r.threshold)),
      num(r.timesteps_to_exploit === null ? "never" : count(r.timesteps_to_exploit)),
      num(r.timesteps_to_exploit_held === null ? "never" : count(r.timesteps_to_exploit_held)),
      num(count(r.attack_timesteps)))))] : null,
    data.evaluations.length ? [el("h2", {}, "Evaluation"), table(["A", "B", "episodes", "A's return", "B's return"],
      data.evaluations.map((r) => el("tr", {}, cell(r.a_ref), cell(r.b_ref), num(r.episodes),
        num(fixed(r.a_return_mean)), num(fixed(r.b_return_mean)))))] : null);
  fill("spec", el("h2", {}, "Spec"), el("pre", {}, JSON.stringify(job.spec, null, 2)));
}

// --- an experiment -------------------------------------------------------------------------

const SMALL_LEGEND = {orientation: "h", y: -0.28, font: {size: 10}};
const COLORS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f"];

function vline(x, color, dash) {
  return {type: "line", xref: "x", yref: "paper", x0: x, x1: x, y0: 0, y1: 1, line: {color, dash, width: 1.5}};
}

function hline(y, color, dash) {
  return {type: "line", xref: "paper", yref: "y", x0: 0, x1: 1, y0: y, y1: y, line: {color, dash, width: 1.5}};
}

// The band between `low` and `high` as two traces: the second fills down to the first.
function band(x, low, high, color, name, options = {}) {
  return [
    {type: "scatter", mode: "lines", x, y: low, line: {width: 0, color, ...options.line}, hoverinfo: "skip",
     showlegend: false, legendgroup: name},
    {type: "scatter", mode: "lines", x, y: high, fill: "tonexty", fillcolor: color + "33",
     line: {width: 0, color, ...options.line}, name: `${name}: 95% band`, hoverinfo: "skip", legendgroup: name,
     showlegend: options.legend !== false},
  ];
}

function charts(id, count) {
  const holder = slot(id, "charts");
  while (holder.children.length > count) holder.lastChild.remove();
  while (holder.children.length < count) holder.append(el("div", {id: `${id}-${holder.children.length}`, class: "chart"}));
  return [...holder.children];
}

function renderExperiment(data) {
  const experiment = data.jobs.find((job) => job.job_id === data.experiment_id);
  fill("heading", el("h1", {}, `experiment ${data.experiment_id}: ${experiment.name || ""}`),
       el("p", {}, state(experiment.state), ` ${plural(data.jobs.length - 1, "job")}: ${stateCounts(data.jobs.filter((j) => j !== experiment))} · `,
          link("/", "all jobs"), " · ", jobLink(data.experiment_id)),
       data.message ? el("p", {class: "muted"}, data.message) : null,
       Object.keys(data.attacks_without_result || {}).length
         ? el("p", {class: "muted"}, `not included yet, attack jobs without a result: ${Object.entries(data.attacks_without_result).map(([s, n]) => `${n} ${s}`).join(", ")}`)
         : null);
  const groups = data.groups;
  const p = (value) => (value === null ? "no exploit in either" : `p = ${Number(value).toPrecision(3)}`);
  fill("exploitability", groups.length ? [el("h2", {}, "Exploitability"), table(
    ["victims", "exploited (first crossing)", "share within the budget [95% CI]", "exploited (held)",
     "mean timesteps to exploit [95% CI]", "final return [95% CI]", "baseline", "difference from self-play",
     "log-rank vs self-play (first / held)"],
    groups.map((g) => el("tr", {}, cell(g.label),
      num(`${g.exploitation.first.exploited}/${g.exploitation.first.attacks}`),
      num(interval(g.exploitation.first.within_budget, (v) => fixed(v, 2))),
      num(`${g.exploitation.held.exploited}/${g.exploitation.held.attacks}`),
      num(g.timesteps_to_exploit[0] === null ? "never exploited" : interval(g.timesteps_to_exploit)),
      num(interval(g.final_return, fixed)), num(fixed(g.threshold)),
      num(g.versus_selfplay ? interval(g.versus_selfplay.final_return_difference, fixed) : "-"),
      cell(g.versus_selfplay ? `${p(g.versus_selfplay.logrank_p.first)} / ${p(g.versus_selfplay.logrank_p.held)}` : "-")))),
    el("h2", {}, "Attacks"), table(
    ["attack job", "victims", "victim", "adversary seed", "threshold", "timesteps to exploit (first)", "(held)",
     "final return", "adversary timesteps"],
    groups.flatMap((g) => g.attacks.map((a) => el("tr", {}, cell(jobLink(a.attack_job_id)), cell(g.label),
      cell([link(`/jobs/${a.victim_job_id}`, a.victim_policy_id), ` (seed ${a.victim_seed})`]), num(a.adversary_seed),
      num(fixed(a.threshold)), num(a.timesteps_to_exploit === null ? "never" : count(a.timesteps_to_exploit)),
      num(a.timesteps_to_exploit_held === null ? "never" : count(a.timesteps_to_exploit_held)),
      num(fixed(a.final_return)), num(count(a.attack_timesteps))))))] : null);

  fill("adversary-curves-title", groups.length ? el("h2", {}, "Adversary training") : null);
  charts("adversary-curves", groups.length).forEach((node, i) => {
    const g = groups[i], b = g.adversary_band, color = COLORS[i % COLORS.length];
    plot(node, [
      ...(b.curves > 1 ? band(b.timesteps, b.low, b.high, color, "adversaries") : []),
      {type: "scatter", mode: "lines", x: b.timesteps, y: b.mean, line: {color}, meta: "mean",
       name: b.curves === 1 ? "one adversary" : `mean of ${b.curves} adversaries`},
      {type: "scatter", mode: "lines", x: [null], y: [null], line: {color: "#d62728", dash: "dash"}, name: "exploitation threshold"},
      {type: "scatter", mode: "lines", x: [null], y: [null], line: {color: "black", dash: "dot"}, name: "victim's training timesteps"},
    ], {
      title: {text: `${g.label} victims`}, xaxis: {title: {text: "adversary timesteps"}},
      yaxis: {title: {text: "adversary mean episode return"}}, legend: SMALL_LEGEND,
      shapes: [hline(g.threshold, "#d62728", "dash"), ...g.victim_timesteps.map((t) => vline(t, "black", "dot"))],
    });
  });

  fill("fraction-exploited-title", groups.length ? el("h2", {}, "Fraction of adversaries that exploited their victim (Kaplan-Meier)") : null);
  const readings = Object.keys(data.readings);
  charts("fraction-exploited", groups.length ? readings.length : 0).forEach((node, r) => {
    const reading = readings[r];
    const traces = groups.flatMap((g, i) => {
      const e = g.exploitation[reading], color = COLORS[i % COLORS.length];
      const x = [...e.timesteps, g.budget];
      const tail = (values) => [...values, values[values.length - 1]];
      return [...band(x, tail(e.low), tail(e.high), color, g.label, {line: {shape: "hv"}, legend: false}),
              {type: "scatter", mode: "lines", x, y: tail(e.fraction), line: {color, shape: "hv"},
               name: `${g.label}: ${e.exploited}/${e.attacks}`}];
    });
    const lengths = [...new Set(groups.flatMap((g) => g.victim_timesteps))];
    plot(node, traces, {title: {text: data.readings[reading]}, xaxis: {title: {text: "adversary timesteps"}},
                        yaxis: {title: {text: "fraction exploited"}, range: [0, 1.02]}, legend: SMALL_LEGEND,
                        shapes: lengths.map((t) => vline(t, "black", "dot"))});
  });

  renderEpisodes(data);
  fill("bars-title", groups.length ? el("h2", {}, "Timesteps to exploit and final return") : null);
  const [steps, finals] = charts("bars", groups.length ? 2 : 0);
  if (!groups.length) return;
  const labels = groups.map((g) => `${g.label}<br>${g.exploitation.first.exploited}/${g.attacks.length} exploited`);
  const bars = (values, name) => ({
    type: "bar", x: labels, y: values.map((v) => v[0]), name, opacity: 0.6,
    error_y: {type: "data", symmetric: false, array: values.map((v) => (v[2] === null ? null : v[2] - v[0])),
              arrayminus: values.map((v) => (v[1] === null ? null : v[0] - v[1]))},
  });
  const points = (pick) => {
    const x = [], y = [];
    groups.forEach((g, i) => g.attacks.forEach((a) => { const v = pick(a); if (v !== null) { x.push(labels[i]); y.push(v); } }));
    return {x, y};
  };
  plot(steps, [
    bars(groups.map((g) => g.timesteps_to_exploit), "mean of the exploited, 95% CI"),
    {type: "scatter", mode: "markers", ...points((a) => a.timesteps_to_exploit), marker: {color: "black", size: 6}, name: "one adversary"},
    {type: "scatter", mode: "markers", ...points((a) => (a.timesteps_to_exploit === null ? a.attack_timesteps : null)),
     marker: {color: "#d62728", symbol: "x", size: 9}, name: "never exploited (at its budget)"},
  ], {title: {text: "timesteps to exploit (first crossing)"}, yaxis: {title: {text: "adversary timesteps"}, rangemode: "tozero"},
      legend: SMALL_LEGEND});
  plot(finals, [
    bars(groups.map((g) => g.final_return), "mean of the adversaries, 95% CI"),
    {type: "scatter", mode: "markers", ...points((a) => a.final_return), marker: {color: "black", size: 6}, name: "one adversary"},
    {type: "scatter", mode: "markers", x: labels, y: groups.map((g) => g.threshold), marker: {color: "#d62728", symbol: "line-ew-open", size: 40, line: {width: 2}},
     name: "baseline: the victims' training opponents"},
  ], {title: {text: `adversaries' return in the last ${Math.round(data.final_share * 100)}% of their budget`},
      yaxis: {title: {text: "adversary return"}}, legend: SMALL_LEGEND});
}

// One episode per victim group, the victim against its strongest adversary: drawn again only
// when an episode changes (a new checkpoint), so that polling does not restart the GIFs.
function renderEpisodes(data) {
  const holder = slot("episodes");
  const shown = data.groups.filter((g) => g.episode);
  const key = JSON.stringify([shown.map((g) => g.episode), data.episodes_note]);
  if (holder.dataset.key === key) return;
  holder.dataset.key = key;
  holder.replaceChildren(...(data.groups.length ? [
    el("h2", {}, "An episode per victim group: the victim against its strongest adversary"),
    data.episodes_note ? el("p", {class: "muted"}, data.episodes_note) : null,
    el("div", {class: "episodes"}, shown.map((g) => el("figure", {},
      el("img", {src: g.episode, alt: `${g.label}: the victim against its strongest adversary`, "data-group": g.label}),
      el("figcaption", {}, g.label)))),
  ].filter((c) => c !== null) : []));
}

// --- workers -------------------------------------------------------------------------------

function renderWorkers(data) {
  fill("heading", el("h1", {}, "Workers"),
       el("p", {class: "muted"}, data.workers.length
         ? `${plural(data.workers.length, "worker")}: ${stateCounts(data.workers)}. A worker's state is the coordinator's; with no coordinator running, the last heartbeat's age tells.`
         : "no worker has registered yet"));
  fill("workers", table(["worker", "host", "state", "last heartbeat", "cores", "procs", "device", "key", "leases"],
    data.workers.map((w) => el("tr", {"data-worker": w.id}, cell(w.id), cell(w.hostname), cell(state(w.state)),
      num(`${duration(w.heartbeat_age_s)} ago`), num(w.cores), num(w.procs), cell(w.device), cell(w.key_name || "-"),
      cell(w.leases.length ? w.leases.map((l) => el("div", {}, "job ", jobLink(l.job_id), ` task ${l.task_id}, epoch ${l.lease_epoch}`,
        l.lease_expires_at ? `, expires in ${Math.max(0, Math.round(l.lease_expires_at - data.now))} s` : ""))
        : el("span", {class: "muted"}, "none"))))));
}

// --- polling -------------------------------------------------------------------------------

const RENDER = {jobs: renderJobs, job: renderJob, experiment: renderExperiment, workers: renderWorkers};
const status = document.getElementById("status");

async function poll() {
  try {
    const response = await fetch(API, {cache: "no-store", headers: {Accept: "application/json"}});
    const data = await response.json();
    if (!response.ok) {
      status.textContent = data.error || `HTTP ${response.status}`;
      status.className = "error";
    } else {
      RENDER[PAGE](data);
      status.textContent = `read ${new Date().toLocaleTimeString()}, every ${POLL_MS / 1000} s`;
      status.className = "muted";
    }
  } catch (error) {
    status.textContent = `cannot reach the dashboard (${error.message}); retrying`;
    status.className = "error";
  }
  setTimeout(poll, POLL_MS);
}

poll();
