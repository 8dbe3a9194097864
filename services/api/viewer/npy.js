// Reader of numpy's .npy format (version 1-3, C order): what the tile, costmap and dynamic routes send.

const TYPES = {
  '<f4': Float32Array,
  '<f8': Float64Array,
  '|u1': Uint8Array,
  '<u1': Uint8Array,
  '|i1': Int8Array,
};

/** Parse .npy bytes into {dtype, shape, data}; throws Error on anything else. Row 0 of a map = lowest y. */
export function parseNpy(buffer) {
  const bytes = new Uint8Array(buffer);
  const magic = [0x93, 0x4e, 0x55, 0x4d, 0x50, 0x59]; // \x93NUMPY
  if (bytes.length < 10 || magic.some((b, i) => bytes[i] !== b)) throw new Error('not an npy file');
  const major = bytes[6];
  const view = new DataView(buffer);
  const headerLen = major === 1 ? view.getUint16(8, true) : view.getUint32(8, true);
  const start = major === 1 ? 10 : 12;
  const header = new TextDecoder('latin1').decode(bytes.subarray(start, start + headerLen));
  const descr = /'descr':\s*'([^']+)'/.exec(header);
  const fortran = /'fortran_order':\s*(True|False)/.exec(header);
  const shape = /'shape':\s*\(([^)]*)\)/.exec(header);
  if (!descr || !fortran || !shape) throw new Error('bad npy header');
  if (fortran[1] === 'True') throw new Error('Fortran-order npy is not supported');
  const Type = TYPES[descr[1]];
  if (!Type) throw new Error(`npy dtype ${descr[1]} is not supported`);
  const dims = shape[1].split(',').map((s) => s.trim()).filter((s) => s.length).map(Number);
  const count = dims.reduce((a, b) => a * b, 1);
  const offset = start + headerLen;
  if (offset + count * Type.BYTES_PER_ELEMENT > buffer.byteLength) throw new Error('truncated npy');
  // numpy aligns the data to 64 bytes, but copy rather than trust it when it is not.
  const data = offset % Type.BYTES_PER_ELEMENT === 0
    ? new Type(buffer, offset, count)
    : new Type(buffer.slice(offset, offset + count * Type.BYTES_PER_ELEMENT));
  return { dtype: descr[1], shape: dims, data };
}
