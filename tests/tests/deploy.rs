//! What can be checked of `deploy/` here: the Zenoh configs parse with the zenoh
//! crate, the certificate script runs, the shell scripts parse.

use std::process::Command;

use autombpo_tests::*;

#[test]
fn zenoh_configs_parse() {
    for file in ["deploy/zenohd/router.json5", "deploy/zenohd/client.json5"] {
        let path = root().join(file);
        zenoh::Config::from_file(&path).unwrap_or_else(|e| panic!("{file}: {e}"));
    }
}

#[test]
fn test_certificates_are_made() {
    let out = TempDir::new("certs");
    let status = Command::new(root().join("deploy/zenohd/make-test-certs.sh")).arg(out.path()).status().unwrap();
    assert!(status.success());
    for file in ["tls/ca.crt", "tls/router.crt", "tls/router.key", "credentials.txt"] {
        assert!(out.path().join(file).is_file(), "{file} missing");
    }
    let creds = std::fs::read_to_string(out.path().join("credentials.txt")).unwrap();
    assert_eq!(creds.lines().count(), 4);
}

#[test]
fn shell_scripts_parse() {
    for file in
        ["deploy/slurm/autombpo.sbatch", "deploy/zenohd/make-test-certs.sh", "scripts/setup.sh", "scripts/demo.sh"]
    {
        let status = Command::new("bash").arg("-n").arg(root().join(file)).status().unwrap();
        assert!(status.success(), "{file} does not parse");
    }
}
