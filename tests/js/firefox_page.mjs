// Open the viewer page in Firefox (WebDriver BiDi through puppeteer-core, the system's Firefox),
// wait for it to load, screenshot it and print {ok, stats, errors, version} as JSON.
// Usage: node firefox_page.mjs URL OUT.png   (under xvfb-run: Firefox's WebGL needs a display)
import puppeteer from "puppeteer-core";

const [url, out] = process.argv.slice(2);
const browser = await puppeteer.launch({
  browser: "firefox", executablePath: process.env.FIREFOX || "/usr/bin/firefox-esr", headless: false,
});
try {
  const page = await browser.newPage();
  const errors = [];
  page.on("console", (m) => { if (m.type() === "error") errors.push(m.text()); });
  page.on("pageerror", (e) => errors.push(String(e)));
  await page.goto(url);
  await page.waitForFunction("window.viewer && window.viewer.ready !== undefined");
  const ok = await page.evaluate("window.viewer.ready.then(() => 'ok', (e) => String(e))");
  await new Promise((r) => setTimeout(r, 2000));
  const stats = await page.evaluate("window.viewer.stats ? window.viewer.stats() : null");
  await page.screenshot({ path: out });
  process.stdout.write(JSON.stringify({ ok, stats, errors, version: await browser.version() }));
} finally {
  await browser.close();
}
