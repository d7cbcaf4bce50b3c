// BC7 (BPTC) block decoding in JavaScript: the viewer's fallback where WebGL2 lacks
// EXT_texture_compression_bptc, or where a bc7 package's texel grid is not in whole 4 x 4
// blocks (which WebGL2 refuses). decodeBC7(bytes, width, height) -> RGBA8 texels, row 0
// first, from ceil(width / 4) x ceil(height / 4) blocks of 16 bytes in row-major order.
//
// The tables below (subset of each pixel for the 64 two- and three-subset partitions, and
// the anchor pixels of subsets 1 and 2) were read back by decoding crafted blocks with
// texture2ddecoder (the Python decoder unibtf uses); tests/viewer/test_parity_formats.py
// checks this decoder against it bit for bit.

// 2 bits per pixel: pixel i's subset in bits 2i .. 2i + 1
const PARTITION2 = [
  0x50505050, 0x40404040, 0x54545454, 0x54505040, 0x50404000, 0x55545450,
  0x55545040, 0x54504000, 0x50400000, 0x55555450, 0x55544000, 0x54400000,
  0x55555440, 0x55550000, 0x55555500, 0x55000000, 0x55150100, 0x00004054,
  0x15010000, 0x00405054, 0x00004050, 0x15050100, 0x05010000, 0x40505054,
  0x00404050, 0x05010100, 0x14141414, 0x05141450, 0x01155440, 0x00555500,
  0x15014054, 0x05414150, 0x44444444, 0x55005500, 0x11441144, 0x05055050,
  0x05500550, 0x11114444, 0x41144114, 0x44111144, 0x15055054, 0x01055040,
  0x05041050, 0x05455150, 0x14414114, 0x50050550, 0x41411414, 0x00141400,
  0x00041504, 0x00105410, 0x10541000, 0x04150400, 0x50410514, 0x41051450,
  0x05415014, 0x14054150, 0x41050514, 0x41505014, 0x40011554, 0x54150140,
  0x50505500, 0x00555050, 0x15151010, 0x54540404,
];
const PARTITION3 = [
  0xaa685050, 0x6a5a5040, 0x5a5a4200, 0x5450a0a8, 0xa5a50000, 0xa0a05050,
  0x5555a0a0, 0x5a5a5050, 0xaa550000, 0xaa555500, 0xaaaa5500, 0x90909090,
  0x94949494, 0xa4a4a4a4, 0xa9a59450, 0x2a0a4250, 0xa5945040, 0x0a425054,
  0xa5a5a500, 0x55a0a0a0, 0xa8a85454, 0x6a6a4040, 0xa4a45000, 0x1a1a0500,
  0x0050a4a4, 0xaaa59090, 0x14696914, 0x69691400, 0xa08585a0, 0xaa821414,
  0x50a4a450, 0x6a5a0200, 0xa9a58000, 0x5090a0a8, 0xa8a09050, 0x24242424,
  0x00aa5500, 0x24924924, 0x24499224, 0x50a50a50, 0x500aa550, 0xaaaa4444,
  0x66660000, 0xa5a0a5a0, 0x50a050a0, 0x69286928, 0x44aaaa44, 0x66666600,
  0xaa444444, 0x54a854a8, 0x95809580, 0x96969600, 0xa85454a8, 0x80959580,
  0xaa141414, 0x96960000, 0xaaaa1414, 0xa05050a0, 0xa0a5a5a0, 0x96000000,
  0x40804080, 0xa9a8a9a8, 0xaaaaaa44, 0x2a4a5254,
];
const ANCHOR2 = [
  15, 15, 15, 15, 15, 15, 15, 15,
  15, 15, 15, 15, 15, 15, 15, 15,
  15, 2, 8, 2, 2, 8, 8, 15,
  2, 8, 2, 2, 8, 8, 2, 2,
  15, 15, 6, 8, 2, 8, 15, 15,
  2, 8, 2, 2, 2, 15, 15, 6,
  6, 2, 6, 8, 15, 15, 2, 2,
  15, 15, 15, 15, 15, 2, 2, 15,
];
const ANCHOR3A = [
  3, 3, 15, 15, 8, 3, 15, 15,
  8, 8, 6, 6, 6, 5, 3, 3,
  3, 3, 8, 15, 3, 3, 6, 10,
  5, 8, 8, 6, 8, 5, 15, 15,
  8, 15, 3, 5, 6, 10, 8, 15,
  15, 3, 15, 5, 15, 15, 15, 15,
  3, 15, 5, 5, 5, 8, 5, 10,
  5, 10, 8, 13, 15, 12, 3, 3,
];
const ANCHOR3B = [
  15, 8, 8, 3, 15, 15, 3, 8,
  15, 15, 15, 15, 15, 15, 15, 8,
  15, 8, 15, 3, 15, 8, 15, 8,
  3, 15, 6, 10, 15, 15, 10, 8,
  15, 3, 15, 10, 10, 8, 9, 10,
  6, 15, 8, 15, 3, 6, 6, 8,
  15, 3, 15, 15, 15, 15, 15, 15,
  15, 15, 15, 15, 3, 15, 15, 8,
];

// subsets, partition bits, rotation bits, index-selection bits, colour bits, alpha bits,
// per-endpoint p-bits, shared p-bits, index bits, secondary index bits (modes 0 .. 7)
const MODES = [
  [3, 4, 0, 0, 4, 0, 1, 0, 3, 0],
  [2, 6, 0, 0, 6, 0, 0, 1, 3, 0],
  [3, 6, 0, 0, 5, 0, 0, 0, 2, 0],
  [2, 6, 0, 0, 7, 0, 1, 0, 2, 0],
  [1, 0, 2, 1, 5, 6, 0, 0, 2, 3],
  [1, 0, 2, 0, 7, 8, 0, 0, 2, 2],
  [1, 0, 0, 0, 7, 7, 1, 0, 4, 0],
  [2, 6, 0, 0, 5, 5, 1, 0, 2, 0],
];
const WEIGHTS = {
  2: [0, 21, 43, 64],
  3: [0, 9, 18, 27, 37, 46, 55, 64],
  4: [0, 4, 9, 13, 17, 21, 26, 30, 34, 38, 43, 47, 51, 55, 60, 64],
};

function unquantise(x, bits) {
  return bits >= 8 ? x : (x << (8 - bits)) | (x >> (2 * bits - 8));
}

function interpolate(e0, e1, index, bits) {
  const w = WEIGHTS[bits][index];
  return ((64 - w) * e0 + w * e1 + 32) >> 6;
}

/** Decode the 16-byte block at bytes[off] into out[0 .. 63] (RGBA of 4 x 4 pixels). */
function decodeBlock(bytes, off, out) {
  let pos = 0;
  const read = (n) => {
    let v = 0;
    for (let i = 0; i < n; i++, pos++) v |= ((bytes[off + (pos >> 3)] >> (pos & 7)) & 1) << i;
    return v;
  };
  let mode = 0;
  while (mode < 8 && read(1) === 0) mode++;
  if (mode === 8) { // reserved: the block decodes to transparent black
    out.fill(0);
    return;
  }
  const [ns, pb, rb, isb, cb, ab, epb, spb, ib, ib2] = MODES[mode];
  const part = read(pb);
  const rotation = read(rb);
  const selector = read(isb);
  const channels = ab ? 4 : 3;
  const ep = [];
  for (let i = 0; i < 2 * ns; i++) ep.push([0, 0, 0, 255]);
  for (let c = 0; c < 3; c++) for (let i = 0; i < 2 * ns; i++) ep[i][c] = read(cb);
  if (ab) for (let i = 0; i < 2 * ns; i++) ep[i][3] = read(ab);
  let cbits = cb, abits = ab;
  if (epb || spb) {
    const shared = spb ? Array.from({ length: ns }, () => read(1)) : null;
    for (let i = 0; i < 2 * ns; i++) {
      const p = spb ? shared[i >> 1] : read(1);
      for (let c = 0; c < channels; c++) ep[i][c] = (ep[i][c] << 1) | p;
    }
    cbits += 1;
    if (ab) abits += 1;
  }
  for (let i = 0; i < 2 * ns; i++) {
    for (let c = 0; c < 3; c++) ep[i][c] = unquantise(ep[i][c], cbits);
    if (ab) ep[i][3] = unquantise(ep[i][3], abits);
  }
  const subset = (i) => (ns === 1 ? 0 : ((ns === 2 ? PARTITION2 : PARTITION3)[part] >>> (2 * i)) & 3);
  const anchor = (i) => i === 0 || (ns === 2 && i === ANCHOR2[part])
    || (ns === 3 && (i === ANCHOR3A[part] || i === ANCHOR3B[part]));
  const primary = new Array(16), secondary = new Array(16);
  for (let i = 0; i < 16; i++) primary[i] = read(anchor(i) ? ib - 1 : ib);
  if (ib2) for (let i = 0; i < 16; i++) secondary[i] = read(i === 0 ? ib2 - 1 : ib2);
  for (let i = 0; i < 16; i++) {
    const s = subset(i), e0 = ep[2 * s], e1 = ep[2 * s + 1];
    let ci = primary[i], cbi = ib, ai = primary[i], abi = ib;
    if (ib2) {
      if (selector) { ci = secondary[i]; cbi = ib2; } else { ai = secondary[i]; abi = ib2; }
    }
    const px = [0, 0, 0, 255];
    for (let c = 0; c < 3; c++) px[c] = interpolate(e0[c], e1[c], ci, cbi);
    if (ab) px[3] = interpolate(e0[3], e1[3], ai, abi);
    if (rotation) { const t = px[3]; px[3] = px[rotation - 1]; px[rotation - 1] = t; }
    out.set(px, 4 * i);
  }
}

/** BC7 blocks -> Uint8Array RGBA8 of width x height texels (the padded blocks cropped). */
export function decodeBC7(bytes, width, height) {
  const bw = Math.ceil(width / 4), bh = Math.ceil(height / 4);
  if (bytes.length !== bw * bh * 16) {
    throw new Error(`BC7: ${bytes.length} bytes for ${width} x ${height} texels, expected ${bw * bh * 16}`);
  }
  const out = new Uint8Array(width * height * 4);
  const block = new Uint8Array(64);
  for (let by = 0; by < bh; by++) {
    for (let bx = 0; bx < bw; bx++) {
      decodeBlock(bytes, 16 * (by * bw + bx), block);
      for (let y = 0; y < 4; y++) {
        const row = 4 * by + y;
        if (row >= height) break;
        for (let x = 0; x < 4; x++) {
          const col = 4 * bx + x;
          if (col >= width) break;
          out.set(block.subarray(4 * (4 * y + x), 4 * (4 * y + x) + 4), 4 * (row * width + col));
        }
      }
    }
  }
  return out;
}
