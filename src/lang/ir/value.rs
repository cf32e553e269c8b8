//! Shaped values: scalars, vectors and row-major matrices of any scalar.

#[derive(Debug, Clone, PartialEq)]
pub enum Val<S> {
    Scalar(S),
    Vector(Vec<S>),
    Matrix { rows: usize, cols: usize, data: Vec<S> },
}

impl<S: Copy> Val<S> {
    pub fn elems(&self) -> &[S] {
        match self {
            Val::Scalar(s) => std::slice::from_ref(s),
            Val::Vector(v) => v,
            Val::Matrix { data, .. } => data,
        }
    }

    /// Same shape, new elements.
    pub fn map<T: Copy>(&self, mut f: impl FnMut(S) -> T) -> Val<T> {
        match self {
            Val::Scalar(s) => Val::Scalar(f(*s)),
            Val::Vector(v) => Val::Vector(v.iter().map(|x| f(*x)).collect()),
            Val::Matrix { rows, cols, data } => {
                Val::Matrix { rows: *rows, cols: *cols, data: data.iter().map(|x| f(*x)).collect() }
            }
        }
    }

    pub fn shape(&self) -> (usize, usize) {
        match self {
            Val::Scalar(_) => (0, 0),
            Val::Vector(v) => (v.len(), 0),
            Val::Matrix { rows, cols, .. } => (*rows, *cols),
        }
    }

    pub fn as_scalar(&self) -> Option<S> {
        match self {
            Val::Scalar(s) => Some(*s),
            _ => None,
        }
    }
}
