//! Retrieval over the experiences: the nearest ones to a query vector by cosine similarity.
//!
//! `Flat` is exact search over normalised vectors kept in one contiguous buffer: at the project's scale
//! (thousands to tens of thousands of experiences) it is as fast as an approximate index and never
//! misses (RECIPES.md measured HNSW buying nothing at 10,000). The memory keeps its experiences' vectors
//! behind `Index`: in a `Flat` by default, in a Qdrant collection a fleet shares (`qdrant`).

use crate::experience::Experience;

/// Where the memory keeps the vectors of its experiences. Shared by reference: a search runs beside
/// puts and deletes, with no lock of the memory's held across it (a remote index's call may take long).
pub trait Index: Send + Sync + std::fmt::Debug {
    /// Adds or replaces the vector of each experience in `batch`; refuses a vector of the wrong length or
    /// with no direction.
    fn put(&self, batch: &[(&Experience, &[f32])]) -> Result<(), IndexError>;
    fn delete(&self, id: u64) -> Result<(), IndexError>;
    fn is_empty(&self) -> Result<bool, IndexError>;
    /// The `k` experiences most similar to `query`, most similar first.
    fn nearest(&self, query: &[f32], k: usize) -> Result<Vec<Found>, IndexError>;
}

/// An experience `nearest` found: with the experience itself when the index holds it (a shared one may
/// hold experiences this replica's log does not), else by id.
#[derive(Debug, Clone, PartialEq)]
pub struct Found {
    pub id: u64,
    pub similarity: f32,
    pub experience: Option<Experience>,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum IndexError {
    #[error("vector of {found} values, the index holds {dimension}")]
    Dimension { dimension: usize, found: usize },
    #[error("vector with no direction (zero or not finite)")]
    Degenerate,
    #[error("{0}")]
    Backend(String),
}

/// `vector` scaled to unit length, if it has `dimension` values and a direction.
pub fn unit(vector: &[f32], dimension: usize) -> Result<Vec<f32>, IndexError> {
    if vector.len() != dimension {
        return Err(IndexError::Dimension { dimension, found: vector.len() });
    }
    let norm = vector.iter().map(|v| v * v).sum::<f32>().sqrt();
    if !(norm.is_finite() && norm > 0.0) {
        return Err(IndexError::Degenerate);
    }
    Ok(vector.iter().map(|v| v / norm).collect())
}

/// Exact cosine search.
#[derive(Debug, Clone)]
pub struct Flat {
    dimension: usize,
    ids: Vec<u64>,
    /// `ids.len() * dimension` values, each row of unit length.
    rows: Vec<f32>,
}

impl Flat {
    pub fn new(dimension: usize) -> Self {
        Self { dimension, ids: Vec::new(), rows: Vec::new() }
    }

    /// Adds or replaces the vector of `id`.
    pub fn insert(&mut self, id: u64, vector: &[f32]) -> Result<(), IndexError> {
        let unit = unit(vector, self.dimension)?;
        match self.ids.iter().position(|&i| i == id) {
            Some(row) => self.rows[row * self.dimension..(row + 1) * self.dimension].copy_from_slice(&unit),
            None => {
                self.ids.push(id);
                self.rows.extend_from_slice(&unit);
            }
        }
        Ok(())
    }

    /// Removes `id`; whether it was there.
    pub fn remove(&mut self, id: u64) -> bool {
        let Some(row) = self.ids.iter().position(|&i| i == id) else { return false };
        self.ids.swap_remove(row);
        let last = self.ids.len();
        if row != last {
            let (head, tail) = self.rows.split_at_mut(last * self.dimension);
            head[row * self.dimension..(row + 1) * self.dimension].copy_from_slice(&tail[..self.dimension]);
        }
        self.rows.truncate(last * self.dimension);
        true
    }

    pub fn len(&self) -> usize {
        self.ids.len()
    }

    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }

    /// The `k` ids most similar to `query`, most similar first, with their cosine similarity.
    pub fn search(&self, query: &[f32], k: usize) -> Result<Vec<(u64, f32)>, IndexError> {
        let unit = unit(query, self.dimension)?;
        let mut best: Vec<(u64, f32)> = Vec::with_capacity(k + 1);
        for (id, row) in self.ids.iter().zip(self.rows.chunks_exact(self.dimension)) {
            let score = dot(row, &unit);
            if best.len() < k || best.last().is_some_and(|&(_, worst)| score > worst) {
                let at = best.partition_point(|&(_, s)| s >= score);
                best.insert(at, (*id, score));
                best.truncate(k);
            }
        }
        Ok(best)
    }
}

/// A `Flat` as the memory's index: searches share the lock, puts and deletes take it alone (all in
/// process).
impl Index for std::sync::RwLock<Flat> {
    fn put(&self, batch: &[(&Experience, &[f32])]) -> Result<(), IndexError> {
        let mut flat = self.write().unwrap_or_else(std::sync::PoisonError::into_inner);
        batch.iter().try_for_each(|(experience, vector)| flat.insert(experience.id, vector))
    }

    fn delete(&self, id: u64) -> Result<(), IndexError> {
        self.write().unwrap_or_else(std::sync::PoisonError::into_inner).remove(id);
        Ok(())
    }

    fn is_empty(&self) -> Result<bool, IndexError> {
        Ok(self.read().unwrap_or_else(std::sync::PoisonError::into_inner).is_empty())
    }

    fn nearest(&self, query: &[f32], k: usize) -> Result<Vec<Found>, IndexError> {
        let found = self.read().unwrap_or_else(std::sync::PoisonError::into_inner).search(query, k)?;
        Ok(found.into_iter().map(|(id, similarity)| Found { id, similarity, experience: None }).collect())
    }
}

/// The dot product in eight independent lanes, which the compiler turns into SIMD (a single running sum
/// cannot be reordered, so it stays one multiply-add at a time: four times slower at 384 values).
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let (lanes_a, lanes_b) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = lanes_a.remainder().iter().zip(lanes_b.remainder()).map(|(x, y)| x * y).sum();
    let mut acc = [0.0f32; 8];
    for (x, y) in lanes_a.zip(lanes_b) {
        for i in 0..8 {
            acc[i] += x[i] * y[i];
        }
    }
    acc.iter().sum::<f32>() + tail
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_nearest_come_first_and_replaced_or_removed_rows_are_gone() {
        let mut index = Flat::new(3);
        for (id, v) in [(1, [1.0, 0.0, 0.0]), (2, [0.0, 1.0, 0.0]), (3, [1.0, 1.0, 0.0]), (4, [0.0, 0.0, 2.0])] {
            index.insert(id, &v).expect("valid");
        }
        let hits = index.search(&[2.0, 0.1, 0.0], 3).expect("valid");
        assert_eq!(hits.iter().map(|h| h.0).collect::<Vec<_>>(), vec![1, 3, 2], "{hits:?}");
        assert!((hits[0].1 - 2.0 / 4.01f32.sqrt()).abs() < 1e-6, "cosine: {hits:?}");
        index.insert(2, &[2.0, 0.0, 0.0]).expect("replaces");
        assert!(index.remove(1) && !index.remove(1));
        assert_eq!(index.len(), 3);
        let hits = index.search(&[1.0, 0.0, 0.0], 10).expect("valid");
        assert_eq!(hits.iter().map(|h| h.0).collect::<Vec<_>>(), vec![2, 3, 4], "{hits:?}");
        assert_eq!(index.search(&[1.0, 0.0], 1), Err(IndexError::Dimension { dimension: 3, found: 2 }));
        assert_eq!(index.insert(9, &[0.0, 0.0, 0.0]), Err(IndexError::Degenerate));
        assert_eq!(index.search(&[f32::NAN, 0.0, 0.0], 1), Err(IndexError::Degenerate));
    }

    #[test]
    fn it_matches_a_brute_force_sort() {
        // A fixed pseudo-random set: every query's top 5 equals the full sort's.
        let mut state = 12345u64;
        let mut next = || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((state >> 33) as f32 / (1u64 << 31) as f32) - 0.5
        };
        let vectors: Vec<Vec<f32>> = (0..500).map(|_| (0..13).map(|_| next()).collect()).collect();
        let mut index = Flat::new(13);
        for (id, v) in vectors.iter().enumerate() {
            index.insert(id as u64, v).expect("valid");
        }
        let cosine = |a: &[f32], b: &[f32]| {
            let dot: f32 = a.iter().zip(b).map(|(x, y)| x * y).sum();
            dot / (a.iter().map(|x| x * x).sum::<f32>().sqrt() * b.iter().map(|x| x * x).sum::<f32>().sqrt())
        };
        for q in vectors.iter().take(20) {
            let mut all: Vec<(u64, f32)> = vectors.iter().enumerate().map(|(i, v)| (i as u64, cosine(q, v))).collect();
            all.sort_by(|a, b| b.1.total_cmp(&a.1));
            let hits = index.search(q, 5).expect("valid");
            assert_eq!(hits.iter().map(|h| h.0).collect::<Vec<_>>(), all[..5].iter().map(|h| h.0).collect::<Vec<_>>());
        }
    }
}
