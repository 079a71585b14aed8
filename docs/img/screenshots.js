// The UI screenshots of docs/operations.md, after the main job ran through `flow stack up`:
//   flow stack up && prefect deployment run pipeline/default --watch
//   npm install playwright-core@1            (Debian's chromium at /usr/bin/chromium)
//   node docs/img/screenshots.js <table2-<format>-report artifact id> <table2-<format> artifact id> \
//        <Model 64's MLflow run id> <its experiment id> <dataset version>
// (`prefect artifact inspect table2-simplified-report` gives the id; the run id is the
// champion's of cvae-latent64-fit.) Writes img/*.png relative to the working directory.
const { chromium } = require('playwright-core');
(async () => {
  const browser = await chromium.launch({ executablePath: '/usr/bin/chromium',
    args: ['--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run', '--disable-background-networking',
           '--disable-component-update', '--disable-sync'] });
  const page = await browser.newPage({ viewport: { width: 1400, height: 1000 } });
  const [mdId, tableId, runId, expId] = process.argv.slice(2);
  const clickIf = async (sel) => { try { await page.locator(sel).first().click({ timeout: 3000 }); } catch (e) {} };
  // Prefect: the markdown Table 2 artifact
  await page.goto(`http://127.0.0.1:4200/artifacts/artifact/${mdId}`, { waitUntil: 'networkidle' });
  await page.waitForTimeout(2000);
  await clickIf('button:has-text("Skip")');
  await clickIf('button:has-text("Dismiss")');
  await page.waitForTimeout(1000);
  await page.screenshot({ path: 'img/prefect_artifacts.png', fullPage: false });
  // Prefect: the table artifact
  await page.goto(`http://127.0.0.1:4200/artifacts/artifact/${tableId}`, { waitUntil: 'networkidle' });
  await page.waitForTimeout(2000);
  await clickIf('button:has-text("Skip")');
  await page.screenshot({ path: 'img/prefect_table2.png', fullPage: false });
  // MLflow: the run's artifacts, an evaluation figure open
  await page.goto(`http://127.0.0.1:5000/#/experiments/${expId}/runs/${runId}/artifacts`, { waitUntil: 'load' });
  await page.waitForTimeout(3000);
  await clickIf('[aria-label="Close"]');
  await clickIf('button[aria-label*="lose"]');
  await page.getByText('evaluation', { exact: true }).first().click();
  await page.waitForTimeout(1500);
  await page.getByText(process.argv[6], { exact: true }).first().click();
  await page.waitForTimeout(1500);
  await page.getByText('eval_paths_cvae-latent64-fit.png', { exact: true }).first().click();
  await page.waitForTimeout(3000);
  await page.screenshot({ path: 'img/mlflow_run.png', fullPage: false });
  await browser.close();
})();
