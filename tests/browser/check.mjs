// Opens the live view in Debian's headless Chromium, waits for data, and reports what the page
// itself drew (window.__viz). Usage: node check.mjs URL SCREENSHOT.png
import { chromium } from "playwright-core";

const [url, shot] = process.argv.slice(2);
const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM || "/usr/bin/chromium",
  args: ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"],
});
try {
  const page = await browser.newPage({ viewport: { width: 1400, height: 1400 } });
  const errors = [];
  page.on("pageerror", e => errors.push(String(e)));
  await page.goto(url);
  // the LIDAR view holds a scan's points, at least one extracted and one predicted line
  await page.waitForFunction(() => {
    const d = window.__viz && window.__viz.drawn;
    return d && d.points > 0 && d.lines >= 1 && d.predictions >= 1 && window.__viz.residuals.length > 0;
  }, null, { timeout: 90000 });
  const pick = () => page.evaluate(() => ({
    frames: window.__viz.frames, plotTime: window.__viz.plotTime, plotPoints: window.__viz.plotPoints,
    residuals: window.__viz.residuals.length, track: window.__viz.track.length,
    mapPlanes: window.__viz.map ? window.__viz.map.planes.length : 0,
    drawn: window.__viz.drawn, stages: Object.keys(window.__viz.stages),
  }));
  const before = await pick();
  await page.waitForTimeout(2500);
  const after = await pick();
  await page.screenshot({ path: shot, fullPage: true });
  console.log(JSON.stringify({ before, after, errors }));
} finally {
  await browser.close();
}
