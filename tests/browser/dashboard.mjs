// The dashboard in a real browser (Debian's chromium through playwright-core), against a real
// srdh-server that tests/browser/dashboard_test.sh started and fed. Asserts what a user looks
// for: the scene is there, its numbers are GetStats', the rebuild's progress reaches done,
// the plots have points, unknown figures read "n/a". Saves a screenshot.
import { chromium } from "playwright-core";
import assert from "node:assert/strict";
import { readFileSync } from "node:fs";

const url = process.env.DASHBOARD_URL, sceneId = process.env.SCENE_ID, shot = process.env.SCREENSHOT;
const stats = JSON.parse(readFileSync(process.env.STATS_JSON, "utf8"));  // `srdh stats --json` after the traffic
const browser = await chromium.launch({ executablePath: process.env.CHROMIUM || "/usr/bin/chromium", args: ["--no-sandbox"] });
let failed = false;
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
    await page.close();
    console.log(`dashboard (${scheme}): scene, numbers, rebuild, plots: ok`);
  }
} catch (e) {
  failed = true;
  console.error(e);
} finally {
  await browser.close();
}
process.exit(failed ? 1 : 0);
