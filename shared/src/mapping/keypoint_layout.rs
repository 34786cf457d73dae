//! Where each extractor's keypoints sit in an image's one list of keypoints: COLMAP sees
//! every extractor's keypoints of an image concatenated, in extractor order; the bundle
//! keeps them per extractor. The build and the COLMAP export both go through this.

/// Per image, the keypoint count and the offset of each extractor in the concatenation.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct KeypointLayout {
    offsets: Vec<Vec<usize>>,
    counts: Vec<Vec<usize>>,
}

impl KeypointLayout {
    /// From the keypoint count of each extractor on each image.
    pub fn new(counts: Vec<Vec<usize>>) -> Self {
        let offsets = counts
            .iter()
            .map(|per_extractor| {
                per_extractor
                    .iter()
                    .scan(0usize, |next, &n| {
                        let offset = *next;
                        *next += n;
                        Some(offset)
                    })
                    .collect()
            })
            .collect();
        KeypointLayout { offsets, counts }
    }

    /// The index in `image`'s concatenated keypoints of keypoint `keypoint` of `extractor`.
    pub fn index(&self, image: usize, extractor: usize, keypoint: usize) -> usize {
        self.offsets[image][extractor] + keypoint
    }

    /// The (extractor, keypoint) at `index` of `image`'s concatenated keypoints; `None`
    /// past the end (or for an image the layout does not have).
    pub fn locate(&self, image: usize, index: usize) -> Option<(usize, usize)> {
        let offsets = self.offsets.get(image)?;
        let extractor = offsets.iter().rposition(|&o| o <= index)?;
        let keypoint = index - offsets[extractor];
        (keypoint < self.counts[image][extractor]).then_some((extractor, keypoint))
    }

    /// The (image, extractor, keypoint) of each element of a COLMAP track ((image id,
    /// 2D point index), image ids being indices + 1) that is a keypoint of the layout.
    pub fn locate_track(&self, track: &[(u32, u32)]) -> Vec<(usize, usize, usize)> {
        track
            .iter()
            .filter_map(|&(image_id, index)| {
                let image = (image_id as usize).checked_sub(1)?;
                let (x, k) = self.locate(image, index as usize)?;
                Some((image, x, k))
            })
            .collect()
    }

    /// Every keypoint of `image`.
    pub fn total(&self, image: usize) -> usize {
        self.counts[image].iter().sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn index_and_locate_are_inverse_even_with_empty_sets() {
        let layout = KeypointLayout::new(vec![vec![3, 0, 2], vec![0, 4, 1]]);
        assert_eq!(layout.total(0), 5);
        assert_eq!(layout.index(0, 2, 1), 4);
        for image in 0..2 {
            for index in 0..layout.total(image) {
                let (x, k) = layout.locate(image, index).unwrap();
                assert_eq!(layout.index(image, x, k), index);
            }
            assert_eq!(layout.locate(image, layout.total(image)), None);
        }
        assert_eq!(layout.locate(1, 0), Some((1, 0)), "the empty first set is skipped");
        assert_eq!(layout.locate(5, 0), None);
    }
}
