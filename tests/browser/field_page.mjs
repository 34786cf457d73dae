// Drives the field page of `localizer serve` in Debian's headless Chromium, as a crew
// would use it: a phone-sized page and a desktop-sized page each upload the same query
// photo through the form at the same moment (so one of them waits in the queue), then the
// desktop page uploads a file that is not an image. With GEOLOCATION (`LAT,LON,ACCURACY`)
// the phone's browser is allowed to give that location and the phone page ticks "Use this
// phone's location". Prints what the pages showed as JSON on stdout;
// tests/tests/field_page.rs judges it.
//
//   node field_page.mjs URL PHOTO CAMERA_LINE BAD_FILE SCREENSHOT_DIR [GEOLOCATION]
//   (CHROMIUM: the browser, default /usr/bin/chromium)
import { chromium } from "playwright-core";

const [url, photo, camera, badFile, shots, geolocation] = process.argv.slice(2);
if (!shots) {
  console.error("usage: node field_page.mjs URL PHOTO CAMERA_LINE BAD_FILE SCREENSHOT_DIR [GEOLOCATION]");
  process.exit(2);
}
const TIMEOUT_MS = 300_000;
const browser = await chromium.launch({ executablePath: process.env.CHROMIUM || "/usr/bin/chromium", args: ["--no-sandbox"] });

const viewports = [
  { name: "phone", viewport: { width: 390, height: 844 }, isMobile: true, hasTouch: true, deviceScaleFactor: 2 },
  { name: "desktop", viewport: { width: 1280, height: 900 }, isMobile: false, hasTouch: false, deviceScaleFactor: 1 },
];

// What the status line said, in order, collected in the page.
const watchStatus = () => {
  window.__statusTexts = [];
  document.addEventListener("DOMContentLoaded", () => {
    const el = document.getElementById("status-text");
    new MutationObserver(() => {
      const t = el.textContent;
      if (t && window.__statusTexts[window.__statusTexts.length - 1] !== t) window.__statusTexts.push(t);
    }).observe(el, { childList: true, characterData: true, subtree: true });
  });
};

async function open(v) {
  const located = geolocation && v.name === "phone";
  const [latitude, longitude, accuracy] = located ? geolocation.split(",").map(Number) : [];
  const context = await browser.newContext({
    viewport: v.viewport, isMobile: v.isMobile, hasTouch: v.hasTouch, deviceScaleFactor: v.deviceScaleFactor,
    ...(located ? { permissions: ["geolocation"], geolocation: { latitude, longitude, accuracy } } : {}),
  });
  const page = await context.newPage();
  const errors = [];
  page.on("pageerror", (e) => errors.push(String(e)));
  page.on("console", (m) => m.type() === "error" && errors.push(m.text()));
  await page.addInitScript(watchStatus);
  await page.goto(url);
  await page.waitForSelector("#plan[data-ready=true]", { timeout: TIMEOUT_MS });
  return { v, page, errors, located };
}

// Fills the form the way a person does: the photo, then the camera line behind its
// disclosure, opened from the keyboard.
async function fill(page, file, cameraLine, located) {
  await page.getByLabel("Take a photo or choose a file").setInputFiles(file);
  if (located) await page.getByLabel("Use this phone's location").check();
  if (cameraLine) {
    await page.locator("summary", { hasText: "Camera (optional)" }).focus();
    await page.keyboard.press("Enter");
    await page.getByLabel("Camera line").fill(cameraLine);
  }
}

const finished = (page) => page.waitForFunction(() => ["localized", "not-localized", "refused"].includes(document.getElementById("verdict").dataset.state), null, { timeout: TIMEOUT_MS });

async function report(page) {
  return page.evaluate(() => {
    const box = (el) => {
      if (!el) return null;
      const r = el.getBoundingClientRect();
      return { x: r.x, y: r.y, width: r.width, height: r.height };
    };
    const estimate = document.getElementById("estimate");
    const img = document.getElementById("matches");
    const viewBox = document.getElementById("plan").getAttribute("viewBox").split(" ").map(Number);
    return {
      verdict_state: document.getElementById("verdict").dataset.state,
      verdict_status: Number(document.getElementById("verdict").dataset.status),
      verdict_text: document.getElementById("verdict").textContent,
      pose_line: document.getElementById("pose-line").textContent,
      estimate: estimate.getAttribute("visibility") === "visible" ? { x: Number(estimate.dataset.x), y: Number(estimate.dataset.y), screen: box(estimate.querySelector("circle")) } : null,
      plan_box: box(document.getElementById("plan")),
      view_box: viewBox,
      plan_points: document.querySelectorAll("#points path").length,
      plan_cameras: document.querySelectorAll("#cameras g").length,
      matches_width: img.complete ? img.naturalWidth : 0,
      matches_alt: img.alt,
      history: [...document.querySelectorAll("#history li")].map((li) => li.textContent),
      status_texts: window.__statusTexts,
      button_enabled: !document.getElementById("submit").disabled,
      horizontal_overflow: document.documentElement.scrollWidth > window.innerWidth,
      location_offered: !document.getElementById("location-field").hidden,
    };
  });
}

const pages = await Promise.all(viewports.map(open));
for (const { page, located } of pages) await fill(page, photo, camera, located);
// Both at once: the server localizes one at a time, so one page waits behind the other.
await Promise.all(pages.map(({ page }) => page.getByRole("button", { name: "Localize" }).click()));
await Promise.all(pages.map(({ page }) => finished(page)));
const out = { pages: {} };
for (const { v, page, errors } of pages) {
  await page.waitForFunction(() => {
    const img = document.getElementById("matches");
    return document.getElementById("matches-section").hidden || (img.complete && img.naturalWidth > 0);
  }, null, { timeout: TIMEOUT_MS });
  out.pages[v.name] = await report(page);
  const shot = `${shots}/field_page_${v.name}.png`;
  await page.screenshot({ path: shot, fullPage: true });
  out.pages[v.name].screenshot = shot;
  out.pages[v.name].errors = [...errors];
}

// A file that is not an image, from the desktop page.
const { page: desktop } = pages[1];
await desktop.evaluate(() => { document.getElementById("verdict").dataset.state = "busy"; });
await fill(desktop, badFile, "");
await desktop.getByRole("button", { name: "Localize" }).click();
await finished(desktop);
out.bad_file = await report(desktop);
await desktop.screenshot({ path: `${shots}/field_page_bad_file.png`, fullPage: false });

await browser.close();
console.log(JSON.stringify(out, null, 1));
