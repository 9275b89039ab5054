#!/usr/bin/env bash
# The Zenoh config of every role, from a secrets dir (tls/ca.crt, tls/router.{crt,key} and
# credentials.txt, as make-test-certs.sh or your own PKI writes them):
#
#   make-configs.sh SECRETS_DIR ROUTER_ENDPOINT OUT_DIR [MOUNT_DIR]
#
# writes OUT_DIR/router.json5 (router.json5 of this folder, listening on ROUTER_ENDPOINT's
# protocol and port on every interface) and one client config per role (learner, worker,
# envserver, monitor: to ROUTER_ENDPOINT, quic/HOST:PORT as a rule, with the role's user and
# password). MOUNT_DIR is where the processes will see SECRETS_DIR (a Kubernetes Secret's mount
# path, say; default: SECRETS_DIR itself). Pass a client config with --zenoh-config (env server:
# --config) or ZENOH_CONFIG; the files hold passwords and are made readable by their owner only.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
secrets="${1:?usage: make-configs.sh SECRETS_DIR ROUTER_ENDPOINT OUT_DIR [MOUNT_DIR]}"
endpoint="${2:?usage: make-configs.sh SECRETS_DIR ROUTER_ENDPOINT OUT_DIR [MOUNT_DIR]}"
out="${3:?usage: make-configs.sh SECRETS_DIR ROUTER_ENDPOINT OUT_DIR [MOUNT_DIR]}"
mount="${4:-$(cd "$secrets" && pwd)}"
case "$endpoint" in
    quic/*:* | tls/*:*) ;;
    *) echo "make-configs.sh: $endpoint is not quic/HOST:PORT or tls/HOST:PORT (the router takes TLS only)" >&2; exit 1 ;;
esac
for file in tls/ca.crt tls/router.crt tls/router.key credentials.txt; do
    [ -f "$secrets/$file" ] || { echo "make-configs.sh: $secrets/$file is missing (make-test-certs.sh makes a test set)" >&2; exit 1; }
done
port="${endpoint##*:}"
protocol="${endpoint%%/*}"
umask 077
mkdir -p "$out"

sed -e "s|/etc/autombpo/|$mount/|g" -e "s|quic/0.0.0.0:7447|$protocol/0.0.0.0:$port|" "$here/router.json5" >"$out/router.json5"
while IFS=: read -r role password; do
    [ -n "$role" ] || continue
    cat >"$out/$role.json5" <<JSON
// The $role role's client config for the router at $endpoint (made by make-configs.sh).
{
  mode: "client",
  connect: { endpoints: ["$endpoint"] },
  scouting: { multicast: { enabled: false } },
  transport: {
    link: { tls: { root_ca_certificate: "$mount/tls/ca.crt" } },
    auth: { usrpwd: { user: "$role", password: "$password" } },
  },
}
JSON
done <"$secrets/credentials.txt"
echo "wrote $out/{router,learner,worker,envserver,monitor}.json5"
