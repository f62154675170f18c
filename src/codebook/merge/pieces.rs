//! The reads of the first passes (the geometric Gram and row sums, SCE's keys and squares):
//! chunk j of a merged tensor, every input's and, where the pass needs it, the base's, piece
//! by piece, without verifying hashes (the merge pass verifies the same bytes before any
//! output is sent).

use super::{piece_bytes, MergeJob};
use crate::codebook::{Error, Result};
use crate::math::dtype::FloatDtype;
use crate::math::MathError;
use crate::store::{Check, ChunkReader};

/// What [`MergeJob::each_chunk_piece`] feeds: the dtype, the inputs' pieces (selection
/// order) and the base's (when asked for).
pub(super) type ChunkSink<'a> =
    dyn FnMut(FloatDtype, &[&[u8]], Option<&[u8]>) -> std::result::Result<(), MathError> + 'a;

impl MergeJob {
    /// Feeds chunk `j` of float tensor `t`, every input's and (`with_base`) the base's, to
    /// `f` piece by piece.
    pub(super) fn each_chunk_piece(
        &self,
        t: usize,
        j: usize,
        with_base: bool,
        f: &mut ChunkSink,
    ) -> Result<()> {
        let plan = &self.plan[t];
        let missing =
            |what: &str| Error::Internal(format!("a pass over tensor `{}` {what}", plan.name));
        let dtype = plan.float.ok_or_else(|| missing("that is copied"))?;
        let chunks = self.svc.chunks();
        let mut readers = plan
            .chunks
            .iter()
            .map(|c| ChunkReader::open(chunks, &c[j], Check::None))
            .collect::<std::result::Result<Vec<_>, _>>()?;
        let mut base = match (&plan.base, with_base) {
            (Some(b), true) => Some(ChunkReader::open(chunks, &b[j], Check::None)?),
            (None, true) => return Err(missing("without the base's chunks")),
            (_, false) => None,
        };
        let len = readers[0].len();
        let piece = piece_bytes(readers.len()).min(len).max(1);
        for off in (0..len).step_by(piece) {
            let n = piece.min(len - off);
            let ins = readers
                .iter_mut()
                .map(|r| r.piece(n))
                .collect::<std::result::Result<Vec<&[u8]>, _>>()?;
            let b = base.as_mut().map(|r| r.piece(n)).transpose()?;
            f(dtype, &ins, b).map_err(|e| {
                let method = self.method_name.as_str();
                Error::Internal(format!(
                    "the {method} pass over tensor `{}`: {e}",
                    plan.name
                ))
            })?;
        }
        Ok(())
    }
}
