//! For the `safetensors_*` tests: a sink that records everything a
//! `StreamReader` hands it and checks the callback order the `TensorSink` contract promises.

use codemerge::safetensors::{
    Header, Limits, SafetensorsError, StreamReader, TensorInfo, TensorSink,
};

#[derive(Default, Debug)]
pub struct CollectSink {
    pub header: Option<Header>,
    pub raw_header: Vec<u8>,
    /// Bytes received per tensor index.
    pub data: Vec<Vec<u8>>,
    /// Indexes in the order tensor_end arrived.
    pub ended: Vec<usize>,
    pub data_calls: usize,
}

impl TensorSink for CollectSink {
    fn header(&mut self, header: &Header, raw_header: &[u8]) -> Result<(), SafetensorsError> {
        assert!(self.header.is_none(), "header delivered twice");
        self.header = Some(header.clone());
        self.raw_header = raw_header.to_vec();
        self.data = vec![Vec::new(); header.tensors.len()];
        Ok(())
    }

    fn tensor_data(
        &mut self,
        index: usize,
        tensor: &TensorInfo,
        bytes: &[u8],
    ) -> Result<(), SafetensorsError> {
        let header = self.header.as_ref().expect("data before header");
        assert_eq!(
            &header.tensors[index], tensor,
            "tensor does not match its index"
        );
        assert_eq!(
            index,
            self.ended.len(),
            "data for tensor {index} out of order"
        );
        assert!(!bytes.is_empty(), "empty tensor_data call");
        self.data[index].extend_from_slice(bytes);
        assert!(
            self.data[index].len() as u64 <= tensor.nbytes(),
            "more bytes than the tensor has"
        );
        self.data_calls += 1;
        Ok(())
    }

    fn tensor_end(&mut self, index: usize, tensor: &TensorInfo) -> Result<(), SafetensorsError> {
        assert_eq!(index, self.ended.len(), "tensor_end out of order");
        assert_eq!(
            self.data[index].len() as u64,
            tensor.nbytes(),
            "tensor ended early"
        );
        self.ended.push(index);
        Ok(())
    }
}

/// Feeds `file` in pieces of the given sizes (cycled; 0 means "the rest at once").
pub fn stream(
    file: &[u8],
    pieces: &[usize],
    limits: Limits,
) -> Result<(Header, CollectSink), SafetensorsError> {
    let mut sink = CollectSink::default();
    let mut reader = StreamReader::new(limits);
    let mut rest = file;
    let mut i = 0;
    while !rest.is_empty() {
        let want = pieces[i % pieces.len()];
        let n = if want == 0 {
            rest.len()
        } else {
            want.min(rest.len())
        };
        reader.feed(&rest[..n], &mut sink)?;
        rest = &rest[n..];
        i += 1;
    }
    let header = reader.finish(&mut sink)?;
    assert_eq!(sink.header.as_ref(), Some(&header));
    assert_eq!(
        sink.ended.len(),
        header.tensors.len(),
        "not every tensor ended"
    );
    Ok((header, sink))
}

/// A file's bytes read by the reference crate, or its error as text.
pub fn reference_verdict(file: &[u8]) -> Result<usize, String> {
    safetensors::SafeTensors::deserialize(file)
        .map(|st| st.len())
        .map_err(|e| e.to_string())
}

/// A file with this header JSON (unpadded) and data section.
pub fn file_with_header(json: &[u8], data: &[u8]) -> Vec<u8> {
    let mut file = (json.len() as u64).to_le_bytes().to_vec();
    file.extend_from_slice(json);
    file.extend_from_slice(data);
    file
}
