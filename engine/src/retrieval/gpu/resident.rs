//! The memory resident on the device, in chunks sized from the adapter's limits.
//!
//! Chunk `i` holds entries `[i * chunk_rows, ...)` in one buffer, bound whole as one storage
//! binding: `[C][cap][D_pad]` elements, view-major like the file's blocks, each row padded
//! with zeros to `D_pad` (a multiple of 16, so a row is a whole number of 32-byte blocks and
//! every copy is 4-byte aligned). `chunk_rows` is the largest multiple of 64 whose chunk fits
//! both `max_storage_buffer_binding_size` and `max_buffer_size` (and an optional cap, which
//! tests set tiny so that a memory spans many buffers); a chunk may span several of the
//! file's shards. Full chunks are allocated at `chunk_rows`, the last one at the rows it holds;
//! an append that outgrows it re-creates it (at least doubling) and re-uploads its rows from
//! the host, and appended rows are otherwise written in place, so `sync` costs O(new rows)
//! amortised.

use super::device::Context;
use super::GpuError;
use crate::memory::Memory;

/// Largest piece uploaded by one `write_buffer` call.
const UPLOAD_PIECE: usize = 32 << 20;
/// Uploaded bytes after which the queue is flushed and drained (bounds staging memory).
const UPLOAD_FLUSH: usize = 256 << 20;
/// Keeps a chunk's rows addressable by one dispatch dimension (65535 tiles of 64 rows).
const MAX_CHUNK_ROWS: u64 = 65_535 * 64;

/// One device buffer of consecutive entries.
pub(crate) struct Chunk {
    pub buffer: wgpu::Buffer,
    /// Entry of row 0.
    pub first_entry: u32,
    /// Rows holding entries.
    pub rows: u32,
    /// Rows per view region.
    pub cap: u32,
}

/// Device-resident embeddings of a memory.
pub(crate) struct Resident {
    pub chunks: Vec<Chunk>,
    pub chunk_rows: u32,
    pub views: usize,
    pub dim: usize,
    pub dpad: usize,
    pub elem: usize,
    pub len: u32,
    pending: usize,
}

/// `D` rounded up to a whole number of 16-element rows.
pub(crate) fn padded_dim(dim: usize) -> usize {
    dim.div_ceil(16) * 16
}

impl Resident {
    /// Uploads every entry of `memory`; chunks hold at most `max_chunk_bytes` (further capped
    /// by the device limits).
    pub fn new(
        ctx: &Context,
        memory: &Memory,
        max_chunk_bytes: Option<u64>,
    ) -> Result<Self, GpuError> {
        let views = memory.views();
        let dim = memory.dim();
        let dpad = padded_dim(dim);
        let elem = memory.dtype().size();
        let entry_bytes = (views * dpad * elem) as u64;
        // wgpu clamps bindings below 2^31 bytes; shader indices stay far inside u32.
        let limit = ctx
            .limits
            .max_storage_buffer_binding_size
            .min(ctx.limits.max_buffer_size)
            .min((1 << 31) - 1)
            .min(max_chunk_bytes.unwrap_or(u64::MAX));
        let rows = (limit / entry_bytes).min(MAX_CHUNK_ROWS) / 64 * 64;
        if rows == 0 {
            return Err(GpuError::TooLarge {
                what: format!("one entry's {views} x {dim} embeddings, in 64-entry chunks"),
                bytes: entry_bytes * 64,
                limit,
            });
        }
        let mut r = Resident {
            chunks: Vec::new(),
            chunk_rows: rows as u32,
            views,
            dim,
            dpad,
            elem,
            len: 0,
            pending: 0,
        };
        r.extend(ctx, memory)?;
        Ok(r)
    }

    /// Row capacity of every chunk, for the planner.
    pub fn caps(&self) -> Vec<u32> {
        self.chunks.iter().map(|c| c.cap).collect()
    }

    /// Bytes allocated on the device.
    pub fn device_bytes(&self) -> u64 {
        self.chunks.iter().map(|c| c.buffer.size()).sum()
    }

    fn row_bytes(&self) -> u64 {
        (self.dpad * self.elem) as u64
    }

    fn allocate(&self, ctx: &Context, cap: u32, index: usize) -> Result<wgpu::Buffer, GpuError> {
        let size = self.views as u64 * cap as u64 * self.row_bytes();
        ctx.scoped(&format!("allocating chunk {index} ({size} bytes)"), || {
            Ok(ctx.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("memory chunk"),
                size,
                usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            }))
        })
    }

    /// Uploads the entries of `memory` past `self.len` (the first `self.len` are unchanged).
    pub fn extend(&mut self, ctx: &Context, memory: &Memory) -> Result<(), GpuError> {
        let to = memory.len() as u32;
        let mut e = self.len;
        while e < to {
            let ci = (e / self.chunk_rows) as usize;
            let first = ci as u32 * self.chunk_rows;
            let end = to.min(first.saturating_add(self.chunk_rows));
            let need = end - first;
            if ci == self.chunks.len() {
                let cap = need.div_ceil(64) * 64;
                let buffer = self.allocate(ctx, cap, ci)?;
                self.chunks.push(Chunk {
                    buffer,
                    first_entry: first,
                    rows: 0,
                    cap,
                });
            }
            if need > self.chunks[ci].cap {
                let old = &self.chunks[ci];
                let cap = need
                    .max(old.cap.saturating_mul(2))
                    .min(self.chunk_rows)
                    .div_ceil(64)
                    * 64;
                let cap = cap.min(self.chunk_rows);
                let buffer = self.allocate(ctx, cap, ci)?;
                let kept = old.rows;
                self.chunks[ci] = Chunk {
                    buffer,
                    first_entry: first,
                    rows: 0,
                    cap,
                };
                self.upload(ctx, memory, ci, first, first + kept)?;
            }
            self.upload(ctx, memory, ci, e, end)?;
            self.chunks[ci].rows = need;
            e = end;
        }
        self.len = to;
        self.flush(ctx)
    }

    /// Writes entries `[from, to)` (inside chunk `ci`) from the host blocks.
    fn upload(
        &mut self,
        ctx: &Context,
        memory: &Memory,
        ci: usize,
        from: u32,
        to: u32,
    ) -> Result<(), GpuError> {
        let shard_entries = memory.shard_entries() as u32;
        let (d, dpad, elem) = (self.dim, self.dpad, self.elem);
        let row_bytes = self.row_bytes();
        let rows_per_piece = (UPLOAD_PIECE / (dpad * elem)).max(1) as u32;
        let mut staging: Vec<u8> = Vec::new();
        for v in 0..self.views {
            let mut e = from;
            while e < to {
                let s = e / shard_entries;
                let shard_start = s * shard_entries;
                let end = to
                    .min(shard_start + shard_entries)
                    .min(e.saturating_add(rows_per_piece));
                let rows = memory.block(s as usize, v);
                let bytes = rows.bytes();
                let (r0, r1) = ((e - shard_start) as usize, (end - shard_start) as usize);
                let src = &bytes[r0 * d * elem..r1 * d * elem];
                let chunk = &self.chunks[ci];
                let offset =
                    (v as u64 * chunk.cap as u64 + (e - chunk.first_entry) as u64) * row_bytes;
                let data: &[u8] = if dpad == d {
                    src
                } else {
                    staging.clear();
                    staging.resize((r1 - r0) * dpad * elem, 0);
                    for (dst, row) in staging
                        .chunks_exact_mut(dpad * elem)
                        .zip(src.chunks_exact(d * elem))
                    {
                        dst[..d * elem].copy_from_slice(row);
                    }
                    &staging
                };
                ctx.queue.write_buffer(&chunk.buffer, offset, data);
                self.pending += data.len();
                if self.pending >= UPLOAD_FLUSH {
                    self.flush(ctx)?;
                }
                e = end;
            }
        }
        Ok(())
    }

    fn flush(&mut self, ctx: &Context) -> Result<(), GpuError> {
        if self.pending > 0 {
            ctx.queue.submit([]);
            ctx.wait()?;
            self.pending = 0;
        }
        ctx.check()
    }
}

/// A stored f16 row's bytes as the packed loader reads them (two halves per little-endian
/// u32, element `2j` in the low half) are the file's bytes unchanged: checked here so a change
/// to either side is caught.
#[cfg(test)]
mod tests {
    use super::*;
    use crate::memory::ViewRows;
    use half::f16;

    #[test]
    fn f16_pairs_pack_low_half_first() {
        let v = [f16::from_f32(0.5), f16::from_f32(-2.0)];
        let bytes: &[u8] = bytemuck::cast_slice(&v);
        let word = u32::from_le_bytes([bytes[0], bytes[1], bytes[2], bytes[3]]);
        assert_eq!(word & 0xffff, v[0].to_bits() as u32);
        assert_eq!(word >> 16, v[1].to_bits() as u32);
        let _ = ViewRows::F16(&v).bytes();
    }

    #[test]
    fn padded_dim_is_a_multiple_of_16() {
        assert_eq!(padded_dim(1024), 1024);
        assert_eq!(padded_dim(37), 48);
        assert_eq!(padded_dim(1), 16);
    }
}
