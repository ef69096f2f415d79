//! A producer graph whose outputs feed consumer graphs' inputs of the same names, kept where
//! the backend keeps values: `fast` mode's video pass produces per-layer K/V that every action
//! step (or the whole denoising loop) reads. On wgpu they stay in device memory (nothing read
//! back, nothing re-uploaded per step); this host version, the default, carries them as tensors
//! between the runs.

use std::cell::RefCell;
use std::rc::Rc;

use super::{Backend, Executable};
use crate::error::{Error, Result};
use crate::graph::Graph;
use crate::tensor::Tensors;
use crate::weights::WeightStore;

/// How a backend compiles another consumer of a producer's linked outputs.
pub type Binder = Box<dyn Fn(&dyn Backend, &Graph, &WeightStore) -> Result<Box<dyn Executable>>>;

/// A compiled producer (run it first; its consumers read its latest outputs).
pub struct Linked {
    pub producer: Box<dyn Executable>,
    binder: Binder,
}

impl Linked {
    pub fn new(producer: Box<dyn Executable>, binder: Binder) -> Self {
        Linked { producer, binder }
    }
    /// Compiles `consumer` on `backend` (the one that compiled the producer) with its inputs named
    /// like the producer's linked outputs bound to them.
    pub fn bind(&self, backend: &dyn Backend, consumer: &Graph, weights: &WeightStore) -> Result<Box<dyn Executable>> {
        (self.binder)(backend, consumer, weights)
    }
}

type Carry = Rc<RefCell<Option<Tensors>>>;

struct HostProducer {
    inner: Box<dyn Executable>,
    linked: Vec<String>,
    carry: Carry,
}

impl Executable for HostProducer {
    fn run(&mut self, inputs: &Tensors) -> Result<Tensors> {
        let mut out = self.inner.run(inputs)?;
        let mut kept = Tensors::new();
        for name in &self.linked {
            let t = out.remove(name).ok_or_else(|| Error::Input(format!("linked graphs: the producer has no output {name}")))?;
            kept.insert(name.clone(), t);
        }
        *self.carry.borrow_mut() = Some(kept);
        Ok(out)
    }
}

struct HostConsumer {
    inner: Box<dyn Executable>,
    carry: Carry,
}

impl Executable for HostConsumer {
    fn run(&mut self, inputs: &Tensors) -> Result<Tensors> {
        let carry = self.carry.borrow();
        let Some(kept) = carry.as_ref() else {
            return Err(Error::Input("linked graphs: the consumer ran before its producer".into()));
        };
        let mut all = inputs.clone();
        for (k, v) in kept {
            all.insert(k.clone(), v.clone());
        }
        self.inner.run(&all)
    }
}

/// The host-carried producer (see the module doc).
pub fn host_linked(producer: Box<dyn Executable>, linked: &[String]) -> Linked {
    let carry: Carry = Rc::new(RefCell::new(None));
    let producer = Box::new(HostProducer { inner: producer, linked: linked.to_vec(), carry: carry.clone() });
    let binder: Binder = Box::new(move |backend: &dyn Backend, g: &Graph, w: &WeightStore| -> Result<Box<dyn Executable>> {
        Ok(Box::new(HostConsumer { inner: backend.compile(g, w)?, carry: carry.clone() }))
    });
    Linked::new(producer, binder)
}
