// The Khronos glTF validator on one file: `node scripts/validate_gltf.js FILE.glb` prints the
// error/warning counts and the first messages as JSON; exit status 1 when there is an error.
// scripts/setup.sh installs the validator (npm `gltf-validator`) under .tools/.
const fs = require('fs');
const validator = require(require('path').join(__dirname, '..', '.tools', 'node_modules', 'gltf-validator'));
const path = process.argv[2];
validator.validateBytes(new Uint8Array(fs.readFileSync(path)), { maxIssues: 100 })
  .then((report) => {
    console.log(JSON.stringify({ errors: report.issues.numErrors, warnings: report.issues.numWarnings, messages: report.issues.messages.slice(0, 10) }, null, 1));
    process.exit(report.issues.numErrors === 0 ? 0 : 1);
  })
  .catch((e) => { console.error(e); process.exit(2); });
