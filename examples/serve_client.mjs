// A Node.js (18+) client of sfmap serve: one session, the images of a folder in name order.
//   node examples/serve_client.mjs http://127.0.0.1:8750 frames/ [token]
// Prints one line per image: name, status, latitude, longitude, heading.
import { readdir, readFile } from "node:fs/promises";
import { extname, join } from "node:path";

const [server, folder, token = process.env.SFMAP_TOKEN] = process.argv.slice(2);
const media = { ".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".png": "image/png", ".webp": "image/webp" };
const auth = token ? { Authorization: `Bearer ${token}` } : {};

async function call(method, path, body, type) {
  const response = await fetch(server + path, {
    method, body, headers: { ...auth, ...(type ? { "Content-Type": type } : {}) },
  });
  const answer = response.status === 204 ? null : await response.json();
  if (!response.ok) {
    throw new Error(`${response.status} ${answer.error} (field ${answer.field})`);
  }
  return answer;
}

const { session } = await call("POST", "/sessions");
const names = (await readdir(folder)).filter((n) => media[extname(n).toLowerCase()]).sort();
for (const [k, name] of names.entries()) {
  const image = await readFile(join(folder, name));
  const query = new URLSearchParams({ timestamp_s: (0.1 * k).toFixed(3) });
  const { result } = await call("POST", `/sessions/${session}/localize?${query}`, image,
                                media[extname(name).toLowerCase()]);
  console.log(name, result.status, result.lat_deg ?? "", result.lon_deg ?? "", result.heading_deg ?? "");
}
await call("DELETE", `/sessions/${session}`);
