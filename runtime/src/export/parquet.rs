//! A small columnar table written as Parquet through the `parquet` crate's low-level writer,
//! with the column shapes a LeRobot dataset uses: optional scalars, lists (`LIST` of optional
//! elements, as Arrow writes them), and images (`struct<bytes: binary, path: string>`, the
//! storage of Hugging Face `datasets.Image`).

use parquet::basic::{Compression, LogicalType, Repetition, Type as Physical};
use parquet::data_type::{ByteArray, ByteArrayType, DoubleType, FloatType, Int64Type};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
use parquet::file::writer::SerializedFileWriter;
use parquet::schema::types::{Type, TypePtr};
use std::fs::File;
use std::path::Path;
use std::sync::Arc;

/// The values of one column for a run of rows.
#[derive(Debug, Clone, PartialEq)]
pub enum Column {
    /// `int64`.
    I64(Vec<i64>),
    /// `float` (f32).
    F32(Vec<f32>),
    /// `double`.
    F64(Vec<f64>),
    /// `string`.
    Str(Vec<String>),
    /// `list<float>`, every row `width` long.
    F32List {
        /// Row length.
        width: usize,
        /// `rows * width` values.
        values: Vec<f32>,
    },
    /// `list<string>`.
    StrList(Vec<Vec<String>>),
    /// `struct<bytes: binary, path: string>`.
    Image {
        /// Encoded image files.
        bytes: Vec<Vec<u8>>,
        /// Their names.
        paths: Vec<String>,
    },
}

impl Column {
    fn rows(&self) -> usize {
        match self {
            Column::I64(v) => v.len(),
            Column::F32(v) => v.len(),
            Column::F64(v) => v.len(),
            Column::Str(v) => v.len(),
            Column::F32List { width, values } => values.len() / (*width).max(1),
            Column::StrList(v) => v.len(),
            Column::Image { bytes, .. } => bytes.len(),
        }
    }

    fn schema(&self, name: &str) -> parquet::errors::Result<TypePtr> {
        let prim = |n: &str, t: Physical, logical: Option<LogicalType>| {
            Type::primitive_type_builder(n, t)
                .with_repetition(Repetition::OPTIONAL)
                .with_logical_type(logical)
                .build()
                .map(Arc::new)
        };
        let list = |element: TypePtr| -> parquet::errors::Result<TypePtr> {
            let inner = Type::group_type_builder("list")
                .with_repetition(Repetition::REPEATED)
                .with_fields(vec![element])
                .build()?;
            Ok(Arc::new(
                Type::group_type_builder(name)
                    .with_repetition(Repetition::OPTIONAL)
                    .with_logical_type(Some(LogicalType::List))
                    .with_fields(vec![Arc::new(inner)])
                    .build()?,
            ))
        };
        match self {
            Column::I64(_) => prim(name, Physical::INT64, None),
            Column::F32(_) => prim(name, Physical::FLOAT, None),
            Column::F64(_) => prim(name, Physical::DOUBLE, None),
            Column::Str(_) => prim(name, Physical::BYTE_ARRAY, Some(LogicalType::String)),
            Column::F32List { .. } => list(prim("element", Physical::FLOAT, None)?),
            Column::StrList(_) => list(prim(
                "element",
                Physical::BYTE_ARRAY,
                Some(LogicalType::String),
            )?),
            Column::Image { .. } => Ok(Arc::new(
                Type::group_type_builder(name)
                    .with_repetition(Repetition::OPTIONAL)
                    .with_fields(vec![
                        prim("bytes", Physical::BYTE_ARRAY, None)?,
                        prim("path", Physical::BYTE_ARRAY, Some(LogicalType::String))?,
                    ])
                    .build()?,
            )),
        }
    }
}

/// Rows of named columns.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Table {
    /// Column names, in file order.
    pub names: Vec<String>,
    /// Their values.
    pub columns: Vec<Column>,
}

impl Table {
    /// Adds a column.
    pub fn push(&mut self, name: &str, column: Column) {
        self.names.push(name.to_string());
        self.columns.push(column);
    }

    /// Rows (every column has as many).
    pub fn rows(&self) -> usize {
        self.columns.first().map(Column::rows).unwrap_or(0)
    }
}

/// One Parquet file being written: row groups of [`Table`]s with the same columns.
pub struct ParquetFile {
    writer: SerializedFileWriter<File>,
    shapes: Vec<Column>,
    names: Vec<String>,
}

fn byte_arrays<'a>(v: impl Iterator<Item = &'a [u8]>) -> Vec<ByteArray> {
    v.map(|b| ByteArray::from(b.to_vec())).collect()
}

impl ParquetFile {
    /// Creates `path` with the columns of `like` (their values are not written) and the
    /// file-level key-value metadata `metadata`. Snappy-compressed, no dictionaries.
    pub fn create(
        path: &Path,
        like: &Table,
        metadata: Vec<(String, String)>,
    ) -> parquet::errors::Result<ParquetFile> {
        let mut fields = Vec::new();
        for (name, col) in like.names.iter().zip(&like.columns) {
            fields.push(col.schema(name)?);
        }
        let schema = Arc::new(
            Type::group_type_builder("schema")
                .with_fields(fields)
                .build()?,
        );
        let kv: Vec<KeyValue> = metadata
            .into_iter()
            .map(|(k, v)| KeyValue::new(k, v))
            .collect();
        let props = WriterProperties::builder()
            .set_compression(Compression::SNAPPY)
            .set_dictionary_enabled(false)
            .set_key_value_metadata((!kv.is_empty()).then_some(kv))
            .build();
        let file = File::create(path)?;
        Ok(ParquetFile {
            writer: SerializedFileWriter::new(file, schema, Arc::new(props))?,
            shapes: like.columns.clone(),
            names: like.names.clone(),
        })
    }

    /// Writes `table` as one row group (its columns must be those of `create`).
    pub fn write(&mut self, table: &Table) -> parquet::errors::Result<()> {
        if table.names != self.names
            || table
                .columns
                .iter()
                .zip(&self.shapes)
                .any(|(a, b)| std::mem::discriminant(a) != std::mem::discriminant(b))
        {
            return Err(parquet::errors::ParquetError::General(
                "row group columns differ from the file's".into(),
            ));
        }
        let n = table.rows();
        if table.columns.iter().any(|c| c.rows() != n) {
            return Err(parquet::errors::ParquetError::General(
                "columns of different lengths".into(),
            ));
        }
        let mut rg = self.writer.next_row_group()?;
        for col in &table.columns {
            match col {
                Column::I64(v) => {
                    let mut w = rg.next_column()?.expect("schema column");
                    w.typed::<Int64Type>()
                        .write_batch(v, Some(&vec![1; n]), None)?;
                    w.close()?;
                }
                Column::F32(v) => {
                    let mut w = rg.next_column()?.expect("schema column");
                    w.typed::<FloatType>()
                        .write_batch(v, Some(&vec![1; n]), None)?;
                    w.close()?;
                }
                Column::F64(v) => {
                    let mut w = rg.next_column()?.expect("schema column");
                    w.typed::<DoubleType>()
                        .write_batch(v, Some(&vec![1; n]), None)?;
                    w.close()?;
                }
                Column::Str(v) => {
                    let mut w = rg.next_column()?.expect("schema column");
                    let vals = byte_arrays(v.iter().map(|s| s.as_bytes()));
                    w.typed::<ByteArrayType>()
                        .write_batch(&vals, Some(&vec![1; n]), None)?;
                    w.close()?;
                }
                Column::F32List { width, values } => {
                    // optional list (1) > repeated list (2) > optional element (3).
                    let mut rep = Vec::with_capacity(values.len());
                    for _ in 0..n {
                        rep.push(0i16);
                        rep.extend(std::iter::repeat_n(1i16, width.saturating_sub(1)));
                    }
                    let mut w = rg.next_column()?.expect("schema column");
                    w.typed::<FloatType>().write_batch(
                        values,
                        Some(&vec![3; values.len()]),
                        Some(&rep),
                    )?;
                    w.close()?;
                }
                Column::StrList(rows) => {
                    let (mut vals, mut def, mut rep) = (Vec::new(), Vec::new(), Vec::new());
                    for row in rows {
                        if row.is_empty() {
                            // An empty (not null) list.
                            def.push(1i16);
                            rep.push(0i16);
                        }
                        for (i, s) in row.iter().enumerate() {
                            vals.push(ByteArray::from(s.as_bytes().to_vec()));
                            def.push(3);
                            rep.push(if i == 0 { 0 } else { 1 });
                        }
                    }
                    let mut w = rg.next_column()?.expect("schema column");
                    w.typed::<ByteArrayType>()
                        .write_batch(&vals, Some(&def), Some(&rep))?;
                    w.close()?;
                }
                Column::Image { bytes, paths } => {
                    // optional struct (1) > optional field (2).
                    let mut w = rg.next_column()?.expect("schema column");
                    let vals = byte_arrays(bytes.iter().map(|b| b.as_slice()));
                    w.typed::<ByteArrayType>()
                        .write_batch(&vals, Some(&vec![2; n]), None)?;
                    w.close()?;
                    let mut w = rg.next_column()?.expect("schema column");
                    let vals = byte_arrays(paths.iter().map(|s| s.as_bytes()));
                    w.typed::<ByteArrayType>()
                        .write_batch(&vals, Some(&vec![2; n]), None)?;
                    w.close()?;
                }
            }
        }
        rg.close()?;
        Ok(())
    }

    /// Writes the footer and syncs the file.
    pub fn finish(self) -> parquet::errors::Result<()> {
        let file = self.writer.into_inner()?;
        file.sync_all()?;
        Ok(())
    }
}
