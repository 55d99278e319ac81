#!/usr/bin/env bash
# sfmap serve with curl: open a session, localize two images of a stream, ask for the GeoPose
# alone, close the session. Start the server first, e.g.
#   sfmap serve out/quickstart/map.sfmap.h5 --token s3cret
# then: bash examples/serve_curl.sh IMAGE1.jpg IMAGE2.jpg
set -euo pipefail
SERVER="${SFMAP_SERVER:-http://127.0.0.1:8750}"
AUTH="Authorization: Bearer ${SFMAP_TOKEN:-s3cret}"
first="${1:?an image}"; second="${2:-$1}"

curl -s "$SERVER/health"; echo
curl -s -H "$AUTH" "$SERVER/map"; echo
session=$(curl -s -X POST -H "$AUTH" "$SERVER/sessions" | python3 -c 'import json,sys; print(json.load(sys.stdin)["session"])')
# the image is the body; time and odometry (TUM x,y,z,qx,qy,qz,qw) are query parameters
curl -s -X POST -H "$AUTH" -H 'Content-Type: image/jpeg' --data-binary @"$first" \
  "$SERVER/sessions/$session/localize?timestamp_s=0.0&odometry=0,0,0,0,0,0,1"; echo
curl -s -X POST -H "$AUTH" -H 'Content-Type: image/jpeg' --data-binary @"$second" \
  "$SERVER/sessions/$session/localize?timestamp_s=0.1&odometry=0,0,1,0,0,0,1&format=geopose"; echo
curl -s -o /dev/null -w '%{http_code}\n' -X DELETE -H "$AUTH" "$SERVER/sessions/$session"
