// The dashboard in a real browser (Debian's chromium through playwright-core), against a real
// srdh-server that tests/browser/dashboard_test.sh started and fed. Asserts what a user looks
// for: the scene is there, its numbers are GetStats', the rebuild's progress reaches done,
// the plots have points, unknown figures read "n/a", and at wide and narrow widths the tables
// neither overlap nor are cut off (checkLayout). Saves a screenshot.
import { chromium } from "playwright-core";
import assert from "node:assert/strict";
import { readFileSync } from "node:fs";

const url = process.env.DASHBOARD_URL, sceneId = process.env.SCENE_ID, shot = process.env.SCREENSHOT;
const stats = JSON.parse(readFileSync(process.env.STATS_JSON, "utf8"));  // `srdh stats --json` after the traffic
const browser = await chromium.launch({ executablePath: process.env.CHROMIUM || "/usr/bin/chromium", args: ["--no-sandbox"] });
let failed = false;

// What is wrong with the layout of the scene's tables at the page's present width, as a list of
// sentences (empty: nothing). Measured with bounding boxes in the page itself:
// - the part of each table that can be seen (its box clipped by every ancestor that clips
//   overflow) overlaps no other table's, and the tables' containers overlap no other's;
// - each table lies within its container's box, or the container scrolls sideways
//   (overflow-x auto or scroll, scrollWidth > clientWidth) and scrolled to its end shows the
//   table's right edge: nothing is cut off without a way to reach it;
// - each container lies within the scene's card, and the page is no wider than the window.
function layoutProblems(id) {
  const problems = [];
  const card = document.querySelector(`[data-scene-id="${id}"]`);
  const tables = [...card.querySelectorAll("table[data-table]")];
  const rect = (e) => { const b = e.getBoundingClientRect(); return { l: b.left, r: b.right, t: b.top, b: b.bottom }; };
  // The box overflow is clipped to: the padding box.
  const clip = (e) => { const b = e.getBoundingClientRect(), l = b.left + e.clientLeft, t = b.top + e.clientTop;
                        return { l, r: l + e.clientWidth, t, b: t + e.clientHeight }; };
  const meet = (a, b) => ({ l: Math.max(a.l, b.l), r: Math.min(a.r, b.r), t: Math.max(a.t, b.t), b: Math.min(a.b, b.b) });
  const overlap = (a, b) => { const m = meet(a, b); return m.r - m.l > 0.5 && m.b - m.t > 0.5; };
  const px = (b) => `[${b.l.toFixed(0)}..${b.r.toFixed(0)} x ${b.t.toFixed(0)}..${b.b.toFixed(0)}]`;
  const name = (t) => t.dataset.table;
  const visible = (t) => {
    let v = rect(t);
    for (let a = t.parentElement; a && a !== document.body; a = a.parentElement)
      if (getComputedStyle(a).overflowX !== "visible") v = meet(v, clip(a));
    return v;
  };
  if (tables.length < 3) problems.push(`only ${tables.length} tables: nothing to compare`);
  for (let i = 0; i < tables.length; ++i)
    for (let j = i + 1; j < tables.length; ++j) {
      const a = tables[i], b = tables[j];
      const va = visible(a), vb = visible(b);
      if (overlap(va, vb)) problems.push(`table ${name(a)} ${px(va)} overlaps table ${name(b)} ${px(vb)}`);
      const ca = rect(a.parentElement), cb = rect(b.parentElement);
      if (overlap(ca, cb)) problems.push(`the box of ${name(a)} ${px(ca)} overlaps the box of ${name(b)} ${px(cb)}`);
    }
  const cardBox = clip(card);
  for (const t of tables) {
    const box = t.parentElement, style = getComputedStyle(box), c = clip(box);
    if (t.tBodies[0].rows.length === 0) problems.push(`table ${name(t)} has no rows`);
    const b = rect(t);
    if (b.l < c.l - 0.5) problems.push(`table ${name(t)} starts at ${b.l.toFixed(0)}, left of its box ${px(c)}`);
    if (b.r > c.r + 0.5) {
      const scrolls = ["auto", "scroll"].includes(style.overflowX) && box.scrollWidth > box.clientWidth;
      if (!scrolls) {
        problems.push(`table ${name(t)} ends at ${b.r.toFixed(0)}, past its box ${px(c)}, which does not scroll ` +
                      `(overflow-x ${style.overflowX}, scrollWidth ${box.scrollWidth}, clientWidth ${box.clientWidth})`);
      } else {
        const was = box.scrollLeft;
        box.scrollLeft = box.scrollWidth;
        const end = rect(t).r;
        box.scrollLeft = was;
        if (end > c.r + 0.5) problems.push(`table ${name(t)} scrolled to the end still ends at ${end.toFixed(0)}, past its box ${px(c)}`);
      }
    }
    const o = rect(box);
    if (o.l < cardBox.l - 0.5 || o.r > cardBox.r + 0.5) problems.push(`the box of ${name(t)} ${px(o)} is not within the card ${px(cardBox)}`);
  }
  const doc = document.documentElement;
  if (doc.scrollWidth > doc.clientWidth) problems.push(`the page is ${doc.scrollWidth} px wide in a ${doc.clientWidth} px window`);
  return problems;
}

async function checkLayout(page, scheme) {
  for (const width of [1400, 1366, 1100, 800, 480]) {
    await page.setViewportSize({ width, height: 900 });
    await page.evaluate(() => new Promise((done) => requestAnimationFrame(() => requestAnimationFrame(done))));
    const problems = await page.evaluate(layoutProblems, sceneId);
    assert.deepEqual(problems, [], `layout at ${width} px (${scheme}): ${problems.join("; ")}`);
  }
}
try {
  for (const scheme of ["light", "dark"]) {
    const page = await browser.newPage({ viewport: { width: 1366, height: 900 }, colorScheme: scheme });
    const errors = [];
    page.on("pageerror", (e) => errors.push(String(e)));
    page.on("console", (m) => { if (m.type() === "error") errors.push(m.text()); });
    await page.goto(url);
    const card = page.locator(`[data-scene-id="${sceneId}"]`);
    await card.waitFor({ timeout: 15000 });
    // The rebuild started before the page opened; its progress moves to done.
    await page.waitForSelector(`[data-scene-id="${sceneId}"] [data-field="rebuild-phase"][data-phase="done"]`, { timeout: 120000 });
    assert.equal(await card.locator('[data-field="rebuild-progress"]').getAttribute("data-progress"), "1");
    // The numbers are GetStats': rays per tree and version.
    const scene = stats.find((s) => s.scene_id === sceneId);
    assert.ok(scene, "the scene is in srdh stats --json");
    for (const t of scene.trees) {
      const row = card.locator(`table[data-table="trees"] tr[data-tree="${t.tree}"][data-version="${t.version}"]`);
      const rays = (await row.locator('[data-field="rays"]').innerText()).replace(/[^0-9]/g, "");
      assert.equal(rays, String(t.rays), `rays of ${t.tree} v${t.version}`);
      const steps = (await row.locator('[data-field="steps_per_ray"]').innerText()).trim();
      if (t.tree === "embree") assert.equal(steps, "n/a", "Embree's steps are unknown, not 0");
      else if (t.counted_rays > 0) assert.equal(Number(steps), Number(t.steps_per_ray.toFixed(2)), `steps/ray of ${t.tree}`);
    }
    assert.equal((await card.locator('[data-field="auto-tree"]').innerText()).trim(), scene.auto_tree);
    // The kinds auto timed, one row per tree and layout; the one it answers on is marked.
    assert.equal(await card.locator('table[data-table="timings"] tbody tr').count(), scene.timings.length);
    const marked = card.locator('table[data-table="timings"] tr.answering');
    assert.equal(await marked.count(), 1, "one timed kind answers");
    assert.equal(await marked.getAttribute("data-tree"), scene.auto_tree);
    assert.equal(await marked.getAttribute("data-layout"), scene.auto_layout);
    assert.equal((await card.locator('[data-field="ray-set-size"]').innerText()).replace(/[^0-9]/g, ""), String(scene.ray_set_size));
    // History: the rebuild with its predicted reduction; latency by batch size has rows.
    const rebuilt = card.locator('table[data-table="rebuilds"] tbody tr');
    assert.ok((await rebuilt.count()) >= 1, "a rebuild in the history");
    assert.match(await rebuilt.first().locator('[data-field="predicted"]').innerText(), /%/);
    assert.ok((await card.locator('table[data-table="batches"] tbody tr').count()) >= 1, "latency by batch size");
    // The plots have points after a few polls.
    await page.waitForFunction(() => Number(document.getElementById("status").dataset.polls || 0) >= 3, null, { timeout: 20000 });
    for (const name of ["steps", "mrays"]) {
      const points = Number(await card.locator(`svg[data-plot="${name}"]`).getAttribute("data-points"));
      assert.ok(points >= 3, `plot ${name} has ${points} points`);
    }
    assert.deepEqual(errors, [], "no script errors");
    if (shot) await page.screenshot({ path: shot.replace(/\.png$/, `-${scheme}.png`), fullPage: true });
    // The tables at wide and narrow widths: none runs into another, none is cut off.
    await checkLayout(page, scheme);
    assert.deepEqual(errors, [], "no script errors while resizing");
    await page.close();
    console.log(`dashboard (${scheme}): scene, numbers, rebuild, plots, layout: ok`);
  }
} catch (e) {
  failed = true;
  console.error(e);
} finally {
  await browser.close();
}
process.exit(failed ? 1 : 0);
