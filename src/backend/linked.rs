//! A producer graph whose outputs feed a consumer graph's inputs of the same names, kept where
//! the backend keeps values: `fast` mode's video pass produces per-layer K/V that every action
//! step reads. On wgpu they stay in device memory (nothing read back, nothing re-uploaded per
//! step); this host version, the default, carries them as tensors between the two runs.

use std::cell::RefCell;
use std::rc::Rc;

use super::Executable;
use crate::error::{Error, Result};
use crate::tensor::Tensors;

/// Compiled producer and consumer (run the producer first; the consumer reads its latest outputs).
pub struct Linked {
    pub producer: Box<dyn Executable>,
    pub consumer: Box<dyn Executable>,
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

/// The host-carried pairing of two compiled graphs (see the module doc).
pub fn host_linked(producer: Box<dyn Executable>, consumer: Box<dyn Executable>, linked: &[String]) -> Linked {
    let carry: Carry = Rc::new(RefCell::new(None));
    Linked {
        producer: Box::new(HostProducer { inner: producer, linked: linked.to_vec(), carry: carry.clone() }),
        consumer: Box::new(HostConsumer { inner: consumer, carry }),
    }
}
