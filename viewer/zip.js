// A minimal reader of .zip files (stored and deflated entries) for dropped packages.
// Deflate is undone by the browser's DecompressionStream("deflate-raw").

import { PackageError } from "./package.js";

function u16(view, at) { return view.getUint16(at, true); }
function u32(view, at) { return view.getUint32(at, true); }

async function inflateRaw(bytes) {
  const stream = new Blob([bytes]).stream().pipeThrough(new DecompressionStream("deflate-raw"));
  return new Uint8Array(await new Response(stream).arrayBuffer());
}

/** Read a zip (ArrayBuffer) -> Map path -> Blob of its files. */
export async function readZip(buffer, label) {
  const view = new DataView(buffer);
  // End of central directory: signature 0x06054b50 within the last 64 KiB + 22 bytes.
  let eocd = -1;
  for (let i = buffer.byteLength - 22; i >= Math.max(0, buffer.byteLength - 65557); --i) {
    if (u32(view, i) === 0x06054b50) { eocd = i; break; }
  }
  if (eocd < 0) throw new PackageError(`${label}: not a zip file (no end of central directory)`);
  const count = u16(view, eocd + 10);
  let at = u32(view, eocd + 16);
  const files = new Map();
  const decoder = new TextDecoder();
  for (let n = 0; n < count; ++n) {
    if (at + 46 > buffer.byteLength || u32(view, at) !== 0x02014b50) {
      throw new PackageError(`${label}: corrupted zip central directory`);
    }
    const method = u16(view, at + 10);
    const compressed = u32(view, at + 20);
    const nameLen = u16(view, at + 28), extraLen = u16(view, at + 30), commentLen = u16(view, at + 32);
    const local = u32(view, at + 42);
    const name = decoder.decode(new Uint8Array(buffer, at + 46, nameLen));
    at += 46 + nameLen + extraLen + commentLen;
    if (name.endsWith("/")) continue;
    if (u32(view, local) !== 0x04034b50) throw new PackageError(`${label}: ${name}: bad local header`);
    const start = local + 30 + u16(view, local + 26) + u16(view, local + 28);
    if (start + compressed > buffer.byteLength) throw new PackageError(`${label}: ${name}: truncated`);
    const data = new Uint8Array(buffer, start, compressed);
    if (method === 0) files.set(name, new Blob([data]));
    else if (method === 8) files.set(name, new Blob([await inflateRaw(data)]));
    else throw new PackageError(`${label}: ${name}: unsupported zip method ${method}`);
  }
  return files;
}
